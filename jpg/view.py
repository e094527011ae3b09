"""The geometry of the overhead view: where the target is in the image and the frame turned
to it (used by the autoencoder's aligned input and by the push policy's action frame).

Images are (H, W, C) with rows running along world -y and columns along world +x (the
env's camera looks straight down); channel 4 of the autoencoder's input is the target
mask. Everything here is pure JAX and traceable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def centre_on_mask(x: jax.Array) -> jax.Array:
    """Shift one image (H, W, C) so that its mask's (channel 4) centroid is at the centre.

    What the shift uncovers is zero (black, floor height, no mask). An empty mask
    leaves the image as it is.
    """
    h, w, _ = x.shape
    m = x[..., 4]
    total = m.sum()
    rows = jnp.arange(h, dtype=jnp.float32)
    cols = jnp.arange(w, dtype=jnp.float32)
    cy = jnp.where(total > 0, (m.sum(1) * rows).sum() / jnp.maximum(total, 1), (h - 1) / 2)
    cx = jnp.where(total > 0, (m.sum(0) * cols).sum() / jnp.maximum(total, 1), (w - 1) / 2)
    dy = jnp.round(cy - (h - 1) / 2).astype(jnp.int32)
    dx = jnp.round(cx - (w - 1) / 2).astype(jnp.int32)
    padded = jnp.pad(x, ((h // 2, h // 2), (w // 2, w // 2), (0, 0)))
    return jax.lax.dynamic_slice(padded, (h // 2 + dy, w // 2 + dx, 0), (h, w, x.shape[-1]))


def mask_frame(m: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(row, col) centroid of a mask (H, W) and the angle of its long axis from the image
    columns, radians in (-pi/2, pi/2] (row-down convention); an empty mask gives the
    image centre and 0. The frame :func:`align_on_mask` turns the view into."""
    h, w = m.shape
    m = m.astype(jnp.float32)
    total = jnp.maximum(m.sum(), 1e-6)
    rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    has = m.sum() > 0
    cy = jnp.where(has, (m * rr).sum() / total, (h - 1) / 2)
    cx = jnp.where(has, (m * cc).sum() / total, (w - 1) / 2)
    vyy = (m * (rr - cy) ** 2).sum() / total
    vxx = (m * (cc - cx) ** 2).sum() / total
    vxy = (m * (rr - cy) * (cc - cx)).sum() / total
    theta = jnp.where(has, 0.5 * jnp.arctan2(2 * vxy, vxx - vyy), 0.0)
    return cy, cx, theta


def aligned_to_world(a: jax.Array, theta: jax.Array) -> jax.Array:
    """A push point (..., 3) given in the aligned view's frame (x along its columns, y up
    its rows, z up) to the world's, for the view turned by ``theta`` (:func:`mask_frame`).

    The image's columns run along world +x and its rows down world y, so the aligned
    view's column axis is world (cos, -sin) and its up axis world (sin, cos). The turned
    square is clipped back into [-1, 1]. A numpy ``a`` is turned with numpy (the env's side
    of the training loop, which must not call JAX), anything else with JAX.
    """
    xp = np if isinstance(a, np.ndarray) else jnp
    c, s = xp.cos(theta), xp.sin(theta)
    x = a[..., 0] * c + a[..., 1] * s
    y = -a[..., 0] * s + a[..., 1] * c
    return xp.clip(xp.stack([x, y, a[..., 2]], axis=-1), -1.0, 1.0)


def world_to_aligned(a: jax.Array, theta: jax.Array) -> jax.Array:
    """The inverse of :func:`aligned_to_world`: a point (..., 3) in the world's box
    coordinates to the aligned view's frame, clipped into [-1, 1] (a corner of the world's
    box lies outside the turned one). numpy in, numpy out, as there."""
    xp = np if isinstance(a, np.ndarray) else jnp
    c, s = xp.cos(theta), xp.sin(theta)
    x = a[..., 0] * c - a[..., 1] * s
    y = a[..., 0] * s + a[..., 1] * c
    return xp.clip(xp.stack([x, y, a[..., 2]], axis=-1), -1.0, 1.0)


def align_on_mask(x: jax.Array, zoom: float = 1.0, pixels: tuple | None = None) -> jax.Array:
    """Resample one image (H, W, C) so that the mask's centroid is at the centre and its
    principal (long) axis runs along the image rows; bilinear, zeros outside.

    The grasp closes across the target's narrow side, so after alignment the places
    where the fingers come down lie at fixed pixels above and below the centre. An
    empty mask leaves the image centred as it is, unturned. ``zoom`` > 1 magnifies the
    neighbourhood of the target (the grasp cares about the nearest few centimetres).

    ``pixels``: ``(rows, cols)`` of the output pixels to compute, 1-D (e.g.
    :func:`patch_order`'s); the result is then (N, C) in that order, not (H, W, C).
    """
    h, w, c = x.shape
    if pixels is None:
        rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    else:
        rr, cc = (jnp.asarray(p, jnp.float32) for p in pixels)
    cy, cx, theta = mask_frame(x[..., 4])
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    # output (r, c) around the centre -> input: turn by theta so the output rows follow the long axis
    dr, dc = (rr - (h - 1) / 2) / zoom, (cc - (w - 1) / 2) / zoom
    src_c = cx + dc * cos - dr * sin
    src_r = cy + dc * sin + dr * cos
    return bilinear(x, src_r, src_c)


def patch_order(h: int, w: int, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)`` of an h x w image's pixels in *patch order*: at every one of
    ``levels`` scales, the four pixels (or blocks) of each 2 x 2 patch are consecutive, in
    :func:`jpg.autoencoder.space_to_depth`'s order ((0, 0), (0, 1), (1, 0), (1, 1)), and
    the blocks of 2^levels x 2^levels pixels run in row-major order.

    An image flattened in this order turns each space-to-depth into a plain reshape
    ``(N, C) -> (N / 4, 4C)``, so the encoder runs without a transpose, and after
    ``levels`` of them the remaining pixels are in row-major order, as the image's.
    """
    n = 1 << levels
    if h % n or w % n:
        raise ValueError(f"image {h} x {w} must be divisible by 2^{levels} for {levels} patch levels")
    i = np.arange(h * w)
    within, block = i % (n * n), i // (n * n)
    rows, cols = (block // (w // n)) * n, (block % (w // n)) * n
    for level in range(levels):
        k = (within >> (2 * level)) & 3  # this level's child: 2 * row bit + column bit
        rows, cols = rows + ((k >> 1) << level), cols + ((k & 1) << level)
    return rows, cols


def scale_major_order(h: int, w: int, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, cols)`` of an h x w image's pixels in *scale-major order*, the pixel order of
    the autoencoder's feature-major training layout (:func:`jpg.autoencoder.fm_apply`):
    the finest 2 x 2 patch's child (in :func:`jpg.autoencoder.space_to_depth`'s order) is
    the most significant digit of a pixel's index, the next level's the next, and the
    2^levels x 2^levels blocks, row-major, the least.

    With activations laid out (C, N, B) in this order, each space-to-depth is a reshape to
    (4C, N / 4, B) (channel ``4 c + child``) and each depth-to-space its inverse: the
    network runs with no transpose and every product is a plain matrix product.
    """
    n = 1 << levels
    if h % n or w % n:
        raise ValueError(f"image {h} x {w} must be divisible by 2^{levels} for {levels} patch levels")
    blocks = (h // n) * (w // n)
    i = np.arange(h * w)
    block, digits = i % blocks, i // blocks
    rows, cols = (block // (w // n)) * n, (block % (w // n)) * n
    for level in range(levels):  # level 0, the finest, is the most significant digit
        k = (digits >> (2 * (levels - 1 - level))) & 3
        rows, cols = rows + ((k >> 1) << level), cols + ((k & 1) << level)
    return rows, cols


def bilinear(x: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """Sample the image x (H, W, C) at fractional (rows, cols) (any shape S) -> (*S, C).

    Bilinear, zero outside the image. All channels share the four corner gathers, which
    makes it several times faster on XLA:CPU than ``map_coordinates`` per channel.

    The image is padded with one ring of zeros and the coordinates clamped to [-1, H] x
    [-1, W], so every corner lies inside the padded image: no per-corner bounds test (XLA
    fuses the index arithmetic into each channel's gather, so each test is paid five
    times). A clamped coordinate has fraction 0, so its far corner weighs nothing, and
    the result is exactly that of testing each corner.
    """
    h, w, c = x.shape
    flat = jnp.pad(x, ((1, 1), (1, 1), (0, 0))).reshape((h + 2) * (w + 2), c)
    rows, cols = jnp.clip(rows, -1.0, float(h)), jnp.clip(cols, -1.0, float(w))
    r0, c0 = jnp.floor(rows), jnp.floor(cols)
    fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
    # flat index of corner (r0, c0) in the padded image; the other three are +1, +row, +row+1
    i0 = (r0.astype(jnp.int32) + 1) * (w + 2) + c0.astype(jnp.int32) + 1
    # the far corners of a coordinate clamped to h or w fall one past the padded ring; their
    # weight is 0, and the gather's default mode keeps the read in bounds
    return (
        flat[i0] * (1 - fr) * (1 - fc)
        + flat[i0 + 1] * (1 - fr) * fc
        + flat[i0 + (w + 2)] * fr * (1 - fc)
        + flat[i0 + (w + 3)] * fr * fc
    )


def height_grid(
    depth: jax.Array, mask: jax.Array, theta: jax.Array, grid: int, half_px: tuple, eye_m: float
) -> jax.Array:
    """The heights (metres above the floor) in the push box around the target, as a ``grid``
    x ``grid`` array in the frame turned by ``theta`` (the push policy's, :func:`aligned_to_world`):
    cell ``[i, j]`` covers the box's ``i``-th band from its top (+y of that frame) and ``j``-th
    from its left (-x), and holds the highest of its 2 x 2 bilinear samples of the depth image
    (H, W), read as ``eye_m - depth`` around the mask's centroid. ``half_px``: the box's half
    sides (x, y) in pixels. Samples past the image's edge read its edge (clamped), not the zero
    padding, which would read as a tower."""
    h, w = depth.shape
    cy, cx, _ = mask_frame(mask)
    n = 2 * grid
    u = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n * 2 - 1  # cell centres in [-1, 1]
    ax, ay = jnp.meshgrid(u, -u)  # rows run from the box's top (+y) down, columns from -x
    c, s = jnp.cos(theta), jnp.sin(theta)
    wx, wy = ax * c + ay * s, -ax * s + ay * c  # the frame's point in world box units
    rows = jnp.clip(cy - wy * half_px[1], 0.0, h - 1.0)  # image rows run down world y
    cols = jnp.clip(cx + wx * half_px[0], 0.0, w - 1.0)
    heights = eye_m - bilinear(depth[..., None], rows, cols)[..., 0]
    return heights.reshape(grid, 2, grid, 2).max(axis=(1, 3))


def view_position(mask: jax.Array, theta: jax.Array) -> jax.Array:
    """Where the mask's (H, W) centroid is in the view, (x, y) in [-1, 1] from the image's
    centre to its edges (x along world +x, y along world +y), turned into the frame of
    ``theta`` (:func:`world_to_aligned`'s turn, unclipped). An empty mask gives (0, 0)."""
    h, w = mask.shape
    cy, cx, _ = mask_frame(mask)
    wx, wy = (cx - (w - 1) / 2) / (w / 2), -(cy - (h - 1) / 2) / (h / 2)
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([wx * c - wy * s, wx * s + wy * c])
