"""jpg.view: the view geometry (the target's frame, alignment, centring, bilinear sampling)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import view


def test_centre_on_mask_moves_the_target_to_the_middle():
    x = np.zeros((64, 64, 5), np.float32)
    x[10:14, 50:54, 4] = 1.0
    x[10:14, 50:54, 0] = 0.7
    y = np.asarray(view.centre_on_mask(jnp.asarray(x)))
    rows, cols = np.nonzero(y[..., 4])
    assert abs(rows.mean() - 31.5) <= 0.5 and abs(cols.mean() - 31.5) <= 0.5
    assert y[..., 0].max() == pytest.approx(0.7)
    empty = np.zeros((64, 64, 5), np.float32)
    empty[..., 0] = np.arange(64)[None]
    np.testing.assert_array_equal(view.centre_on_mask(jnp.asarray(empty)), empty)


def test_align_on_mask_centres_and_turns_the_long_axis_to_the_rows():
    rr, cc = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    x = np.zeros((64, 64, 5), np.float32)
    # a 4 x 16 px bar at 45 degrees, off centre
    u = ((cc - 45) + (rr - 20)) / np.sqrt(2)
    v = ((cc - 45) - (rr - 20)) / np.sqrt(2)
    bar = (np.abs(u) <= 8) & (np.abs(v) <= 2)
    x[bar, 4] = 1.0
    y = np.asarray(view.align_on_mask(jnp.asarray(x)))[..., 4] > 0.5
    rows, cols = np.nonzero(y)
    assert abs(rows.mean() - 31.5) < 1.0 and abs(cols.mean() - 31.5) < 1.0
    assert np.ptp(cols) > 3 * np.ptp(rows)  # long along a row, narrow across rows


def test_bilinear_matches_map_coordinates():
    import jax.scipy.ndimage as ndi

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.random((12, 10, 3)), jnp.float32)
    rows = jnp.asarray(rng.uniform(-2, 13, (7, 9)), jnp.float32)
    cols = jnp.asarray(rng.uniform(-2, 11, (7, 9)), jnp.float32)
    got = view.bilinear(x, rows, cols)
    for k in range(3):
        ref = ndi.map_coordinates(x[..., k], jnp.stack([rows, cols]), order=1, mode="constant", cval=0.0)
        np.testing.assert_allclose(got[..., k], ref, atol=1e-5)


def test_bilinear_equals_testing_every_corner_bit_for_bit():
    """The padded, clamped sampling gives exactly what testing each corner against the
    image's bounds gives, far outside the image, on its edges and on whole pixels too."""
    rng = np.random.default_rng(1)
    h, w = 9, 7
    x = jnp.asarray(rng.random((h, w, 5)), jnp.float32)
    edges = np.array([-5.0, -1.0, -0.5, 0.0, 3.0, h - 1.0, h - 0.5, float(h), h + 0.5, 40.0], np.float32)
    rows = np.concatenate([rng.uniform(-3, h + 2, 200).astype(np.float32), np.repeat(edges, len(edges))])
    cols = np.concatenate([rng.uniform(-3, w + 2, 200).astype(np.float32), np.tile(edges * w / h, len(edges))])

    def tested(x, rows, cols):  # every corner tested against the bounds, zero outside
        flat = x.reshape(h * w, -1)
        r0, c0 = jnp.floor(rows), jnp.floor(cols)
        fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
        r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)

        def corner(r, c):
            inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            return jnp.where(inside[..., None], flat[jnp.clip(r, 0, h - 1) * w + jnp.clip(c, 0, w - 1)], 0.0)

        return (
            corner(r0, c0) * (1 - fr) * (1 - fc)
            + corner(r0, c0 + 1) * (1 - fr) * fc
            + corner(r0 + 1, c0) * fr * (1 - fc)
            + corner(r0 + 1, c0 + 1) * fr * fc
        )

    got = np.asarray(jax.jit(view.bilinear)(x, jnp.asarray(rows), jnp.asarray(cols)))
    ref = np.asarray(jax.jit(tested)(x, jnp.asarray(rows), jnp.asarray(cols)))
    assert (got == 0).sum() > 50  # the set reaches well outside the image
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("yaw", [0.0, 0.6, -1.1, 2.0])
def test_aligned_frame_maps_back_to_the_world(env, yaw):
    """A neighbour seen at (u, v) in the aligned view lies along aligned_to_world((u, v)) in
    the tray; the view's column axis is the target's long axis."""
    import jax.numpy as jnp

    from jpg.autoencoder import preprocess
    from jpg.view import align_on_mask, aligned_to_world, mask_frame

    d = np.array([0.05, -0.03])
    scene = [
        {"half_extents": [0.03, 0.012, 0.015], "position": [0.0, 0.0, 0.015], "yaw": yaw},
        {"half_extents": [0.01, 0.01, 0.02], "position": [d[0], d[1], 0.02], "yaw": 0.0},
    ]
    obs, _ = env.reset(seed=0, options={"scene": scene, "target": 0})
    x = preprocess(obs["rgb"], obs["depth"], obs["mask"], env.cfg.camera.eye_height_m, 0.1)
    al = np.asarray(align_on_mask(x))
    h, w = al.shape[:2]
    other = (al[..., 3] > 0.1) & (al[..., 4] < 0.5)
    rr, cc = np.nonzero(other)
    dr, dc = rr.mean() - (h - 1) / 2, cc.mean() - (w - 1) / 2
    uv = np.array([dc, -dr, 0.0]) / np.hypot(dc, dr) * 0.5
    _, _, theta = mask_frame(jnp.asarray(obs["mask"]))
    world = np.asarray(aligned_to_world(jnp.asarray(uv), theta))[:2]
    cos = world @ d / np.linalg.norm(world) / np.linalg.norm(d)
    assert cos > 0.98
    axis = np.asarray(aligned_to_world(jnp.array([0.5, 0.0, 0.0]), theta))[:2]
    long_axis = np.array([np.cos(yaw), np.sin(yaw)])
    assert abs(axis @ long_axis) / np.linalg.norm(axis) > 0.98
