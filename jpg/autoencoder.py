"""The autoencoder: RGB-D + target mask (H, W, 5) to a 128-d latent and back (paper III.B).

Built of *patch layers*: a 2 x 2 stride-2 "convolution" written as space-to-depth
(reshape + transpose) followed by ``nn.Dense``, which XLA:CPU runs as one GEMM. Four
such layers down (32-64-128-256 channels), a dense layer to the latent; the decoder
mirrors it with depth-to-space (no ConvTranspose: it is 5x slower on this CPU).

Input channels, built by :func:`preprocess` from an observation:
  0-2  rgb / 255
  3    height above the floor, ``(eye_height_m - depth) / height_scale_m``
  4    the target mask (0/1)

The reconstruction loss is squared error on colour and height plus a binary
cross-entropy on the mask whose target pixels weigh ``mask_weight`` times more: the
target covers 1-3 % of the image and would otherwise be lost in the background.

Two options, both off in the paper's recipe, are there for the research they invite:
``centre_on_target`` shifts every image so that the mask's centroid is at the centre
(the network then sees the target's surroundings at a fixed place), and
``aux_gsp_weight`` adds a grasp-success head on the latent during training, so the
latent keeps what the predictor needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from jpg.config import bounds
from jpg.losses import focal_loss

IN_CHANNELS = 5


@dataclass(frozen=True)
class AEConfig:
    """The ``[ae]`` section of a recipe."""

    latent_dim: int = field(default=128, metadata=bounds(2, 4096))
    channels: tuple[int, ...] = field(default=(32, 64, 128, 256), metadata=bounds(1, 2048))
    mask_weight: float = field(default=20.0, metadata=bounds(1.0, 1000.0))
    height_scale_m: float = field(default=0.1, metadata=bounds(0.001, 10.0))
    batch_size: int = field(default=128, metadata=bounds(1, 8192))
    epochs: int = field(default=20, metadata=bounds(1, 10_000))
    learning_rate: float = field(default=1e-3, metadata=bounds(1e-6, 1.0))
    weight_decay: float = field(default=1e-4, metadata=bounds(0.0, 1.0))
    augment: bool = True  # random rotations by 90 degrees and flips of the whole view
    centre_on_target: bool = False
    align_to_target: bool = True  # centre *and* turn the mask's long axis to the image rows
    align_zoom: float = field(default=1.5, metadata=bounds(0.25, 8.0))  # with align: magnify about the target
    aux_gsp_weight: float = field(default=3.0, metadata=bounds(0.0, 100.0))
    seed: int = field(default=0, metadata=bounds(0, 2**31 - 1))

    def _check(self) -> str | None:
        if not self.channels:
            return "'channels' must list at least one layer"
        return None


# ------------------------------------------------------------------- inputs
def preprocess(rgb, depth, mask, eye_height_m: float, height_scale_m: float) -> jax.Array:
    """Observation arrays (leading batch axes allowed) to the network's (..., H, W, 5) input.

    rgb: (..., H, W, 3) uint8; depth: (..., H, W) float32 metres; mask: (..., H, W) uint8.
    """
    colour = jnp.asarray(rgb, jnp.float32) / 255.0
    height = (eye_height_m - jnp.asarray(depth, jnp.float32)) / height_scale_m
    m = jnp.asarray(mask, jnp.float32)
    return jnp.concatenate([colour, height[..., None], m[..., None]], axis=-1)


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
    square is clipped back into [-1, 1].
    """
    c, s = jnp.cos(theta), jnp.sin(theta)
    x = a[..., 0] * c + a[..., 1] * s
    y = -a[..., 0] * s + a[..., 1] * c
    return jnp.clip(jnp.stack([x, y, a[..., 2]], axis=-1), -1.0, 1.0)


def align_on_mask(x: jax.Array, zoom: float = 1.0) -> jax.Array:
    """Resample one image (H, W, C) so that the mask's centroid is at the centre and its
    principal (long) axis runs along the image rows; bilinear, zeros outside.

    The grasp closes across the target's narrow side, so after alignment the places
    where the fingers come down lie at fixed pixels above and below the centre. An
    empty mask leaves the image centred as it is, unturned. ``zoom`` > 1 magnifies the
    neighbourhood of the target (the grasp cares about the nearest few centimetres).
    """
    h, w, c = x.shape
    rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    cy, cx, theta = mask_frame(x[..., 4])
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    # output (r, c) around the centre -> input: turn by theta so the output rows follow the long axis
    dr, dc = (rr - (h - 1) / 2) / zoom, (cc - (w - 1) / 2) / zoom
    src_c = cx + dc * cos - dr * sin
    src_r = cy + dc * sin + dr * cos
    return bilinear(x, src_r, src_c)


def bilinear(x: jax.Array, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """Sample the image x (H, W, C) at fractional (rows, cols) (any shape S) -> (*S, C).

    Bilinear, zero outside the image. All channels share the four corner gathers, which
    makes it several times faster on XLA:CPU than ``map_coordinates`` per channel.
    """
    h, w, c = x.shape
    flat = x.reshape(h * w, c)
    r0, c0 = jnp.floor(rows), jnp.floor(cols)
    fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)

    def corner(r, cc):
        inside = (r >= 0) & (r < h) & (cc >= 0) & (cc < w)
        v = flat[jnp.clip(r, 0, h - 1) * w + jnp.clip(cc, 0, w - 1)]
        return jnp.where(inside[..., None], v, 0.0)

    return (
        corner(r0, c0) * (1 - fr) * (1 - fc)
        + corner(r0, c0 + 1) * (1 - fr) * fc
        + corner(r0 + 1, c0) * fr * (1 - fc)
        + corner(r0 + 1, c0 + 1) * fr * fc
    )


def d2(x: jax.Array, k: jax.Array) -> jax.Array:
    """Element ``k`` (0-3) of the symmetries that keep the image axes: identity, the two
    flips and the half turn, on (..., H, W, C) images (augmentation for aligned input)."""

    def flips(a, fr, fc):
        a = jnp.flip(a, -3) if fr else a
        return jnp.flip(a, -2) if fc else a

    branches = [lambda a, fr=fr, fc=fc: flips(a, fr, fc) for fr in (0, 1) for fc in (0, 1)]
    return jax.lax.switch(k, branches, x)


def d4(x: jax.Array, k: jax.Array) -> jax.Array:
    """Element ``k`` (0-7) of the square's symmetry group applied to (..., H, W, C) images."""
    branches = [
        lambda a, r=r, f=f: jnp.rot90(jnp.flip(a, -2) if f else a, r, axes=(-3, -2)) for f in (0, 1) for r in range(4)
    ]
    return jax.lax.switch(k, branches, x)


# ------------------------------------------------------------------ layers
def space_to_depth(x: jax.Array) -> jax.Array:
    """(..., H, W, C) -> (..., H/2, W/2, 4C): each 2 x 2 patch becomes one pixel."""
    *lead, h, w, c = x.shape
    x = x.reshape(*lead, h // 2, 2, w // 2, 2, c)
    x = jnp.moveaxis(x, -4, -3)  # (..., h/2, w/2, 2, 2, c)
    return x.reshape(*lead, h // 2, w // 2, 4 * c)


def depth_to_space(x: jax.Array) -> jax.Array:
    """(..., H, W, 4C) -> (..., 2H, 2W, C): the inverse of :func:`space_to_depth`."""
    *lead, h, w, c4 = x.shape
    c = c4 // 4
    x = x.reshape(*lead, h, w, 2, 2, c)
    x = jnp.moveaxis(x, -3, -4)  # (..., h, 2, w, 2, c)
    return x.reshape(*lead, 2 * h, 2 * w, c)


class Encoder(nn.Module):
    channels: tuple[int, ...]
    latent_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (B, H, W, 5) -> latent (B, latent_dim)."""
        for c in self.channels:
            x = nn.relu(nn.Dense(c)(space_to_depth(x)))
        x = x.reshape(x.shape[0], -1)
        return nn.Dense(self.latent_dim)(x)


class Decoder(nn.Module):
    channels: tuple[int, ...]
    out_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        """z: (B, latent) -> (B, H, W, 5): colour and height values, the mask as a logit."""
        h, w, c_out = self.out_shape
        n = len(self.channels)
        sh, sw = h >> n, w >> n
        x = nn.relu(nn.Dense(sh * sw * self.channels[-1])(z)).reshape(z.shape[0], sh, sw, self.channels[-1])
        outs = list(reversed(self.channels[:-1])) + [c_out]
        for i, c in enumerate(outs):
            x = depth_to_space(nn.Dense(4 * c)(x))
            if i < len(outs) - 1:
                x = nn.relu(x)
        return x


class AutoEncoder(nn.Module):
    channels: tuple[int, ...]
    latent_dim: int
    image_shape: tuple[int, int]
    aux_head: bool = False

    def setup(self):
        self.encoder = Encoder(self.channels, self.latent_dim)
        self.decoder = Decoder(self.channels, (*self.image_shape, IN_CHANNELS))
        if self.aux_head:
            self.head = nn.Sequential([nn.Dense(128), nn.relu, nn.Dense(1)])

    def encode(self, x):
        return self.encoder(x)

    def __call__(self, x):
        z = self.encoder(x)
        recon = self.decoder(z)
        logit = self.head(z)[:, 0] if self.aux_head else jnp.zeros(z.shape[0])
        return recon, z, logit


def make_model(cfg: AEConfig, image_shape: tuple[int, int]) -> AutoEncoder:
    h, w = image_shape
    n = len(cfg.channels)
    if h % (1 << n) or w % (1 << n):
        raise ValueError(f"image {h} x {w} must be divisible by 2^{n} for {n} patch layers")
    return AutoEncoder(tuple(cfg.channels), cfg.latent_dim, (h, w), aux_head=cfg.aux_gsp_weight > 0)


# ------------------------------------------------------------------ training
def reconstruction_loss(recon: jax.Array, x: jax.Array, mask_weight: float) -> tuple[jax.Array, dict]:
    """Mean squared error on colour and height, weighted BCE on the mask (logits)."""
    colour = jnp.mean((recon[..., :3] - x[..., :3]) ** 2)
    height = jnp.mean((recon[..., 3] - x[..., 3]) ** 2)
    m = x[..., 4]
    logit = recon[..., 4]
    bce = optax.sigmoid_binary_cross_entropy(logit, m)
    mask = jnp.mean(bce * jnp.where(m > 0.5, mask_weight, 1.0))
    return colour + height + mask, {"colour_mse": colour, "height_mse": height, "mask_bce": mask}


class AEState(struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def make_optimizer(cfg: AEConfig, steps_total: int) -> optax.GradientTransformation:
    sched = optax.warmup_cosine_decay_schedule(
        0.0, cfg.learning_rate, warmup_steps=min(200, max(1, steps_total // 10)), decay_steps=max(steps_total, 2)
    )
    return optax.adamw(sched, weight_decay=cfg.weight_decay)


def init_state(cfg: AEConfig, model: AutoEncoder, tx: optax.GradientTransformation) -> AEState:
    key = jax.random.key(cfg.seed)
    h, w = model.image_shape
    params = model.init(key, jnp.zeros((1, h, w, IN_CHANNELS)))["params"]
    return AEState(
        step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=jax.random.key_data(key)
    )


def make_inputs(cfg: AEConfig, eye_height_m: float):
    """``(rgb, depth, mask) -> x`` for the network: preprocessing, then the optional
    shift onto the target. Traceable; batched inputs (B, H, W, ...)."""

    def inputs(rgb, depth, mask):
        x = preprocess(rgb, depth, mask, eye_height_m, cfg.height_scale_m)
        if cfg.align_to_target:
            x = jax.vmap(lambda a: align_on_mask(a, cfg.align_zoom))(x)
        elif cfg.centre_on_target:
            x = jax.vmap(centre_on_mask)(x)
        return x

    return inputs


def make_train_step(cfg: AEConfig, model: AutoEncoder, tx: optax.GradientTransformation, eye_height_m: float):
    """A pure jitted ``(state, rgb, depth, mask, label) -> (state, metrics)`` on a batch."""
    inputs = make_inputs(cfg, eye_height_m)

    def loss_fn(params, x, label):
        recon, _, logit = model.apply({"params": params}, x)
        loss, parts = reconstruction_loss(recon, x, cfg.mask_weight)
        if cfg.aux_gsp_weight > 0:
            aux = focal_loss(logit, label).mean()
            loss = loss + cfg.aux_gsp_weight * aux
            parts["aux_focal"] = aux
        return loss, parts

    @jax.jit
    def train_step(state: AEState, rgb, depth, mask, label):
        key = jax.random.wrap_key_data(state.rng)
        key, k_aug = jax.random.split(key)
        x = inputs(rgb, depth, mask)
        if cfg.augment and cfg.align_to_target:
            x = d2(x, jax.random.randint(k_aug, (), 0, 4))
        elif cfg.augment:
            x = d4(x, jax.random.randint(k_aug, (), 0, 8))
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, x, label)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, rng=jax.random.key_data(key))
        return new, {"loss": loss, **parts}

    return train_step


def make_encode(cfg: AEConfig, model: AutoEncoder, eye_height_m: float):
    """A jitted ``(params, rgb, depth, mask) -> latent (B, latent_dim)`` on batches."""
    inputs = make_inputs(cfg, eye_height_m)

    @jax.jit
    def encode(params, rgb, depth, mask):
        return model.apply({"params": params}, inputs(rgb, depth, mask), method=AutoEncoder.encode)

    return encode


def make_eval_loss(cfg: AEConfig, model: AutoEncoder, eye_height_m: float):
    """A jitted ``(params, rgb, depth, mask) -> (loss, parts)`` without augmentation."""
    inputs = make_inputs(cfg, eye_height_m)

    @jax.jit
    def eval_loss(params, rgb, depth, mask):
        x = inputs(rgb, depth, mask)
        recon, _, _ = model.apply({"params": params}, x)
        return reconstruction_loss(recon, x, cfg.mask_weight)

    return eval_loss
