"""Physics and camera on scripted scenes (options["scene"]), checked against geometry."""

import math

import numpy as np

from jpg.sim.config import load_scene
from tests.conftest import grasp_action, push_action

CFG = load_scene()


def block(half, pos, yaw=0.0):
    return {"half_extents": list(half), "position": list(pos), "yaw": yaw}


def test_lone_block_is_grasped_in_19_of_20_poses_and_sizes(env):
    rng = np.random.default_rng(2024)
    b = CFG.blocks
    w = CFG.workspace_half_extent_m - 0.03
    results = []
    for _ in range(20):
        narrow = rng.uniform(*b.narrow_m)
        long = rng.uniform(max(narrow, b.long_m[0]), b.long_m[1])
        height = rng.uniform(*b.height_m)
        half = (narrow / 2, long / 2, height / 2)
        pos = (*rng.uniform(-w, w, 2), height / 2)
        env.reset(seed=0, options={"scene": [block(half, pos, rng.uniform(-math.pi, math.pi))], "target": 0})
        obs, reward, terminated, _, info = env.step(grasp_action())
        assert terminated
        results.append(info["grasp_success"])
        if info["grasp_success"]:
            assert reward == 1.0 and info["num_blocks"] == 0 and obs["mask"].sum() == 0
    assert sum(results) >= 19, results


def test_target_pinched_between_neighbours_is_not_grasped(env):
    # Taller neighbours pressed against both sides of the narrow axis: the open jaw
    # cannot get down beside the target, so the grasp must fail.
    for width in (0.024, 0.03, 0.04):
        h = 0.015
        scene = [
            block((width / 2, 0.025, h), (0.0, 0.0, h)),
            block((0.03, 0.04, 0.02), (width / 2 + 0.03 + 0.0005, 0.0, 0.02)),
            block((0.03, 0.04, 0.02), (-width / 2 - 0.03 - 0.0005, 0.0, 0.02)),
        ]
        env.reset(seed=0, options={"scene": scene, "target": 0})
        _, reward, terminated, _, info = env.step(grasp_action())
        assert terminated and not info["grasp_success"] and reward == 0.0, width
        # ... while the same target alone is grasped: the neighbours are why
        env.reset(seed=0, options={"scene": scene[:1], "target": 0})
        _, _, _, _, info = env.step(grasp_action())
        assert info["grasp_success"], width


def test_push_with_contact_on_a_neighbour_moves_it(env):
    h = 0.015
    half_box = np.asarray(CFG.push.box_m) / 2
    for gap, yaw in ((0.02, 0.0), (0.03, math.pi / 2), (0.025, 2.0)):
        d = np.array([math.cos(yaw), math.sin(yaw)])
        centre = (2 * h + gap) * d
        scene = [block((h, h, h), (0, 0, h)), block((h, 0.02, h), (*centre, h), yaw)]
        _, info0 = env.reset(seed=0, options={"scene": scene, "target": 0})
        before = env.world.pose(env.world.blocks[1])[0]
        # the contact point: the middle of the neighbour's face that looks at the target
        contact = (h + gap) * d
        point = np.array([*(contact / half_box[:2]), 0.0])
        _, _, terminated, _, info = env.step(push_action(*point))
        after = env.world.pose(env.world.blocks[1])[0]
        moved = np.linalg.norm((after - before)[:2])
        assert moved >= 0.02, (gap, yaw, moved)
        # and it moved away from the target, along the radial direction
        assert np.dot((after - before)[:2], d) > 0.015
        np.testing.assert_allclose(info["push_start"][:2], contact, atol=1e-6)
        assert not terminated and info["num_pushes"] == 1


def test_push_off_the_target_leaves_it_alone(env):
    h = 0.015
    env.reset(seed=0, options={"scene": [block((h, h, h), (0, 0, h))], "target": 0})
    # contact 4 cm out: the 1.8 cm-thick fingertips come down clear of the 1.5 cm half-width
    _, _, _, _, info = env.step(push_action(0.8, 0.0, 0.0))
    np.testing.assert_allclose(info["target_position"][:2], [0, 0], atol=2e-3)


def test_mask_empty_when_covered_and_full_when_visible(env):
    h = 0.01
    target = block((h, h, h), (0, 0, h))
    pillars = [block((0.01, 0.03, 0.015), (x, 0, 0.015)) for x in (-0.035, 0.035)]
    lid = block((0.05, 0.045, 0.004), (0, 0, 0.034 + 0.002))
    obs, info = env.reset(seed=0, options={"scene": [target, *pillars, lid], "target": 0})
    assert info["target_position"][2] < 0.012  # still under the lid
    assert obs["mask"].sum() == 0
    obs, _ = env.reset(seed=0, options={"scene": [target, *pillars], "target": 0})
    px = (2 * h / CFG.camera.floor_pixel_m) ** 2
    assert obs["mask"].sum() >= 0.6 * px  # the visible target: about its footprint in pixels


def test_mask_marks_only_the_target(env):
    scene = [block((0.015, 0.02, 0.015), (x, y, 0.015)) for x, y in ((-0.06, 0), (0.0, 0.05), (0.06, -0.03))]
    for t in range(3):
        obs, info = env.reset(seed=0, options={"scene": scene, "target": t})
        rows, cols = np.nonzero(obs["mask"])
        row, col = env.world.camera.pixel_of(info["target_position"][:2])
        assert abs(rows.mean() - row) < 1.5 and abs(cols.mean() - col) < 1.5


def test_depth_of_floor_and_block_top(env):
    top = 0.036
    scene = [
        block((0.02, 0.025, top / 2), (0.03, -0.02, top / 2)),
        block((0.015, 0.015, 0.0125), (-0.07, 0.06, 0.0125)),
    ]
    obs, _ = env.reset(seed=0, options={"scene": scene, "target": 0})
    height = CFG.camera.eye_height_m - obs["depth"]  # straight down: height = eye - depth
    seg = env.world.capture()[2]
    floor = seg == env.world.tray
    assert floor.sum() > 1000
    assert np.abs(height[floor]).max() < 0.005
    top_px = obs["mask"].astype(bool)
    # the face's inner pixels (its edge pixels see the sides)
    inner = top_px & np.roll(top_px, 1, 0) & np.roll(top_px, -1, 0) & np.roll(top_px, 1, 1) & np.roll(top_px, -1, 1)
    assert inner.sum() > 20
    assert np.abs(height[inner] - top).max() < 0.005
    other = seg == env.world.blocks[1]
    assert np.abs(np.median(height[other]) - 0.025) < 0.005


def test_smallest_block_spans_five_pixels(env):
    narrow = CFG.blocks.narrow_m[0]
    h = CFG.blocks.height_m[0] / 2
    w = CFG.workspace_half_extent_m - 0.02
    for x, y in ((0, 0), (w, w), (-w, w)):  # centre and corners (the floor is farthest there)
        obs, _ = env.reset(seed=0, options={"scene": [block((narrow / 2, 0.025, h), (x, y, h))], "target": 0})
        cols = np.nonzero(obs["mask"].any(axis=0))[0]  # yaw 0: the narrow side runs along x = columns
        assert len(cols) >= 5, (x, y, len(cols))


def test_arm_never_occludes_the_capture(env):
    env.reset(seed=3)
    parked = env.world.capture()
    env.world.robot.teleport((0.0, 0.0, 0.35), 0.0, 0.3)  # right over the tray, in view
    over = env.world.capture()
    for a, b in zip(parked, over):
        assert np.array_equal(a, b)
