"""The camera's geometry (jpg/sim/camera.py) against what PyBullet renders."""

import math

import numpy as np

from tests.sim.test_physics import block


def test_a_lone_blocks_silhouette_is_its_rendered_mask_pixel_for_pixel(env):
    rng = np.random.default_rng(7)
    for _ in range(8):
        half = rng.uniform([0.011, 0.015, 0.01], [0.025, 0.03, 0.02])
        pos = (*rng.uniform(-0.1, 0.1, 2), half[2])
        scene = [block(half, pos, rng.uniform(-math.pi, math.pi))]
        obs, info = env.reset(seed=0, options={"scene": scene, "target": 0})
        sil = env.world.camera.box_silhouette(info["target_position"], info["target_orientation"], half)
        assert np.array_equal(sil, obs["mask"].astype(bool))


def test_a_raised_block_looks_larger_as_a_pinhole_says(env):
    """A block resting on another is nearer the eye: its outline grows by h / (h - z)."""
    base, top = (0.04, 0.04, 0.05), (0.02, 0.025, 0.01)
    scene = [block(base, (0.0, 0.0, 0.05)), block(top, (0.0, 0.0, 0.11))]
    obs, info = env.reset(seed=0, options={"scene": scene, "target": 1})
    cam = env.world.camera
    raised = cam.box_silhouette(info["target_position"], info["target_orientation"], top).sum()
    floor = cam.box_silhouette((0.0, 0.0, 0.01), (0, 0, 0, 1), top).sum()
    assert raised == obs["mask"].sum() and raised > 1.3 * floor  # (0.6 / 0.48) ** 2 = 1.56 at the top face


def test_pixel_of_points_at_the_targets_pixels(env):
    obs, info = env.reset(seed=0, options={"scene": [block((0.012, 0.012, 0.01), (0.05, -0.04, 0.01))], "target": 0})
    rows, cols = np.nonzero(obs["mask"])
    row, col = env.world.camera.pixel_of(info["target_position"][:2])
    assert abs(rows.mean() - row) < 0.3 and abs(cols.mean() - col) < 0.3  # a top view: the top face's centre
