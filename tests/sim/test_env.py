"""The gymnasium surface of jpg/PushGrasp-v0: spaces, determinism, episode rules, bad input."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import jpg
from jpg.config import ConfigError
from jpg.sim.config import SceneConfig
from tests.conftest import grasp_action, push_action


def test_registered_and_passes_check_env():
    env = gym.make(jpg.ENV_ID, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_observation_contents(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["rgb"].shape == (64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].dtype == np.float32 and obs["mask"].dtype == np.uint8
    assert set(np.unique(obs["mask"])) <= {0, 1}
    for key in ("target_position", "num_pushes", "target_in_workspace"):
        assert key in info
    assert info["num_pushes"] == 0 and info["target_in_workspace"]
    assert info["num_blocks"] == 11


def _obs_equal(a, b):
    return all(np.array_equal(a[k], b[k]) for k in ("rgb", "depth", "mask"))


def test_same_seed_same_scene_bit_for_bit(env):
    first, info1 = env.reset(seed=123)
    env.step(push_action(0.5, -0.5, 0.0))
    env.reset(seed=7)
    again, info2 = env.reset(seed=123)
    assert _obs_equal(first, again)
    assert np.array_equal(info1["target_position"], info2["target_position"])
    # and a second env agrees too
    other = gym.make(jpg.ENV_ID).unwrapped
    third, _ = other.reset(seed=123)
    other.close()
    assert _obs_equal(first, third)


def test_same_seed_same_push_outcome(env):
    env.reset(seed=5)
    a, *_ = env.step(push_action(0.3, 0.2, -0.4))
    env.reset(seed=5)
    b, *_ = env.step(push_action(0.3, 0.2, -0.4))
    assert _obs_equal(a, b)


def test_different_seeds_different_scenes(env):
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    assert not np.array_equal(a["rgb"], b["rgb"])
    assert not np.array_equal(a["depth"], b["depth"])


def test_grasp_terminates_and_reports(env):
    env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(grasp_action())
    assert terminated and not truncated
    assert isinstance(info["grasp_success"], bool)
    assert reward == float(info["grasp_success"])
    # a grasped target is removed; a missed one stays in the scene
    assert info["num_blocks"] == 11 - int(info["grasp_success"])
    assert (info["target_position"] is None) == info["grasp_success"]
    assert (info["grasp_lift_m"] >= env.cfg.grasp.success_height_m) or not info["grasp_success"]


def _block(half, pos, yaw=0.0):
    return {"half_extents": list(half), "position": list(pos), "yaw": yaw}


def test_grasp_of_a_lone_block_succeeds_and_removes_it(env):
    # a free block on the floor (lone-block grasps succeed, tests/sim/test_physics.py), and
    # a far neighbour that must stay where it is
    scene = [
        _block((0.0125, 0.02, 0.015), (0.02, -0.01, 0.015), 0.5),
        _block((0.015, 0.02, 0.0125), (-0.08, 0.08, 0.0125)),
    ]
    obs0, info0 = env.reset(seed=0, options={"scene": scene, "target": 0})
    target, neighbour = env.world.blocks
    neighbour_pos = env.world.pose(neighbour)[0]
    assert info0["target_index"] == 0 and info0["num_blocks"] == 2 and obs0["mask"].sum() > 20
    obs, reward, terminated, truncated, info = env.step(grasp_action())
    assert info["grasp_success"] is True and reward == 1.0
    assert terminated and not truncated
    # lifted by at least the success height, and by no more than the lift itself
    g = env.cfg.grasp
    assert g.success_height_m <= info["grasp_lift_m"] <= g.lift_m + 0.01
    # removed: gone from the world, the info and the mask; the neighbour is untouched
    assert env.world.blocks == [neighbour] and info["num_blocks"] == 1
    assert info["target_position"] is None and not info["target_in_workspace"]
    assert obs["mask"].sum() == 0
    np.testing.assert_allclose(env.world.pose(neighbour)[0], neighbour_pos, atol=1e-4)


def test_grasp_of_a_boxed_in_block_fails_and_leaves_it(env):
    # taller neighbours 0.5 mm from both sides of the narrow axis: the open jaw cannot get
    # down beside the target
    w, h = 0.03, 0.015
    scene = [
        _block((w / 2, 0.025, h), (0.0, 0.0, h)),
        _block((0.03, 0.04, 0.02), (w / 2 + 0.03 + 0.0005, 0.0, 0.02)),
        _block((0.03, 0.04, 0.02), (-w / 2 - 0.03 - 0.0005, 0.0, 0.02)),
    ]
    obs0, info0 = env.reset(seed=0, options={"scene": scene, "target": 0})
    obs, reward, terminated, truncated, info = env.step(grasp_action())
    assert info["grasp_success"] is False and reward == 0.0
    assert terminated and not truncated
    assert info["grasp_lift_m"] < env.cfg.grasp.success_height_m
    # the target is still there, still the target, about where it was
    assert info["num_blocks"] == 3 and info["target_index"] == 0 and info["target_in_workspace"]
    np.testing.assert_allclose(info["target_position"], info0["target_position"], atol=5e-3)
    assert obs["mask"].sum() > 0.5 * obs0["mask"].sum()


def _poses(env):
    return [np.concatenate(env.world.pose(u)) for u in env.world.blocks]


def test_truncated_after_max_pushes_plus_one(env):
    h = 0.015
    # the target at the centre and a neighbour 2 cm off its +x face
    scene = [_block((h, h, h), (0.0, 0.0, h)), _block((h, 0.02, h), (2 * h + 0.02, 0.0, h))]
    half_box = np.asarray(env.cfg.push.box_m) / 2
    # the push asked for on the refused step: contact on the neighbour's face, radial +x.
    # Carried out, it moves the neighbour several centimetres:
    refused = push_action((h + 0.02) / half_box[0], 0.0, 0.0)
    env.reset(seed=0, options={"scene": scene, "target": 0})
    start = _poses(env)
    env.step(refused)
    assert np.linalg.norm(_poses(env)[1][:2] - start[1][:2]) > 0.02

    env.reset(seed=0, options={"scene": scene, "target": 0})
    # five pushes at far corners of the push box on the -x side, travelling away from
    # the target: they touch no block, so the target certainly stays in the workspace
    clear = [(-0.9, -0.9, 0.0), (-0.9, 0.0, 0.0), (-0.9, 0.9, 0.0), (-0.9, -0.5, 0.5), (-0.9, 0.5, -0.5)]
    for i, point in enumerate(clear):
        obs, _, terminated, truncated, info = env.step(push_action(*point))
        assert not terminated and not truncated and info["num_pushes"] == i + 1
        assert not info.get("push_refused", False) and "push_start" in info
    for a, b in zip(_poses(env), start):
        np.testing.assert_allclose(a[:3], b[:3], atol=2e-3)  # the layout of the control push
    before = _poses(env)
    obs6, reward, terminated, truncated, info = env.step(refused)
    assert truncated and not terminated and reward == 0.0
    assert info["push_refused"] and info["num_pushes"] == 5
    # the sixth push was not carried out: nothing moved, no push was reported
    assert "push_start" not in info and "push_end" not in info
    for a, b in zip(_poses(env), before):
        np.testing.assert_array_equal(a, b)
    assert _obs_equal(obs, obs6)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(refused)


def test_fixed_direction_push_can_push_target_out_of_workspace():
    cfg = SceneConfig()
    from dataclasses import replace

    cfg = replace(cfg, push=replace(cfg.push, direction="fixed", fixed_direction=(1.0, 0.0)))
    env = gym.make(jpg.ENV_ID, scene=cfg).unwrapped
    h = 0.015
    scene = [{"half_extents": [h, h, h], "position": [0.11, 0.0, h], "yaw": 0.0}]
    _, info = env.reset(seed=0, options={"scene": scene, "target": 0})
    assert info["target_in_workspace"]
    # contact on the target's -x face: the fixed +x travel pushes it 5 cm out
    _, _, terminated, _, info = env.step(push_action(-(h + 0.004) / 0.05, 0.0, 0.0))
    assert info["target_position"][0] > 0.135
    assert terminated and not info["target_in_workspace"]
    env.close()


# ------------------------------------------------------------------ bad input
BAD_ACTIONS = [
    ({"primitive": 0, "point": np.array([np.nan, 0, 0], np.float32)}, ValueError, "finite"),
    ({"primitive": 0, "point": np.array([np.inf, 0, 0], np.float32)}, ValueError, "finite"),
    ({"primitive": 0, "point": np.zeros(2, np.float32)}, ValueError, r"shape \(3,\)"),
    ({"primitive": 0, "point": np.zeros((1, 3), np.float32)}, ValueError, r"shape \(3,\)"),
    ({"primitive": 0, "point": np.zeros(3, np.float64)}, TypeError, "float32"),
    ({"primitive": 0, "point": [0.0, 0.0, 0.0]}, TypeError, "numpy float32 array"),
    ({"primitive": 0, "point": np.array([1.5, 0, 0], np.float32)}, ValueError, r"\[-1, 1\]"),
    ({"primitive": 2, "point": np.zeros(3, np.float32)}, ValueError, "0 \\(push\\) or 1 \\(grasp\\)"),
    ({"primitive": 0.5, "point": np.zeros(3, np.float32)}, TypeError, "integer"),
    ({"primitive": 0}, ValueError, "exactly the keys"),
    ({"primitive": 0, "point": np.zeros(3, np.float32), "force": 1}, ValueError, "exactly the keys"),
    (np.zeros(3, np.float32), TypeError, "must be a dict"),
]


@pytest.mark.parametrize("action, exc, words", BAD_ACTIONS)
def test_bad_action_is_refused_and_env_survives(env, action, exc, words):
    obs0, _ = env.reset(seed=4)
    with pytest.raises(exc, match=words):
        env.step(action)
    # nothing moved, the episode goes on, and a reset works
    obs1, _, _, _, info = env.step(push_action(0.9, 0.9, 1.0))
    assert info["num_pushes"] == 1
    again, _ = env.reset(seed=4)
    assert _obs_equal(obs0, again)


def test_step_before_reset_and_after_end(env):
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(grasp_action())
    env.reset(seed=0)
    env.step(grasp_action())
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(grasp_action())
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


GOOD_BLOCK = {"half_extents": [0.015, 0.015, 0.015], "position": [0.0, 0.0, 0.015], "yaw": 0.0}


@pytest.mark.parametrize(
    "options, exc, words",
    [
        ({"scenery": []}, ValueError, "unknown reset option"),
        ({"scene": [{**GOOD_BLOCK, "colour": "red"}]}, ValueError, r"scene'\]\[0\]: unknown key"),
        ({"scene": [{**GOOD_BLOCK, "position": [0, 0]}]}, ValueError, "list of 3 numbers"),
        ({"scene": [{**GOOD_BLOCK, "position": ["a", 0, 0.1]}]}, TypeError, "list of 3 numbers"),
        ({"scene": [{**GOOD_BLOCK, "position": [0.5, 0, 0.1]}]}, ValueError, "over the tray"),
        ({"scene": [{**GOOD_BLOCK, "position": [0, 0, 0.0]}]}, ValueError, "rests on the floor"),
        ({"scene": [{**GOOD_BLOCK, "half_extents": [0, 0.01, 0.01]}]}, ValueError, "half_extents"),
        ({"scene": [{**GOOD_BLOCK, "yaw": "north"}]}, ValueError, "yaw"),
        ({"scene": [{"position": [0, 0, 0.1]}]}, ValueError, "missing key"),
        ({"scene": []}, ValueError, "non-empty list"),
        ({"scene": [GOOD_BLOCK], "target": 3}, ValueError, "index the 1 scene blocks"),
        ({"scene": [GOOD_BLOCK], "target": -1}, ValueError, "non-negative integer"),
        ({"target": 0}, ValueError, "needs options\\['scene'\\]"),
        ({"retry_grasps": "yes"}, ValueError, "retry_grasps'\\] must be True or False"),
    ],
)
def test_bad_reset_options(env, options, exc, words):
    with pytest.raises(exc, match=words):
        env.reset(seed=0, options=options)
    obs, info = env.reset(seed=0, options={"scene": [GOOD_BLOCK]})
    assert info["num_blocks"] == 1 and obs["mask"].sum() > 0


def test_with_retries_a_missed_grasp_leaves_the_episode_going(env):
    """retry_grasps: a missed grasp neither ends the episode nor removes the target; a push and
    another grasp follow. Without it, the first grasp ends the episode."""
    from jpg.eval import cases

    walled = cases.scene("boxed_in", 0)
    env.reset(seed=0, options={**walled, "retry_grasps": True})
    _, reward, terminated, _, info = env.step(grasp_action())
    assert not terminated and reward == 0.0 and not info["grasp_success"] and info["target_in_workspace"]
    env.step(push_action(0.0, -1.0, -0.5))
    _, _, terminated, _, info = env.step(grasp_action())
    assert terminated == info["grasp_success"]
    env.reset(seed=0, options=walled)  # the option is per episode
    _, _, terminated, _, _ = env.step(grasp_action())
    assert terminated


def test_bad_scene_toml_in_make(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text("[blocks]\ncount = 'eleven'\n")
    with pytest.raises(ConfigError, match="blocks.count.*integer"):
        gym.make(jpg.ENV_ID, scene=str(p))
    p.write_text("[camera]\nfisheye = true\n")
    with pytest.raises(ConfigError, match="camera.fisheye.*not a known key"):
        gym.make(jpg.ENV_ID, scene=p)


# Validation scene 4,000,000 + 34 and the four push points a trained policy chose there: after
# a grasp, the same pushes on the same scene in the same env ended in another view (the
# engine's caches keep the history), until rebuild() came before the reset.
HISTORY_SCENE = 4_000_034
HISTORY_PUSHES = [
    (-0.36779895424842834, -0.9292119145393372, -0.5868977904319763),
    (0.020511098206043243, -0.9257169961929321, -0.22541435062885284),
    (0.29261714220046997, -0.698506772518158, -0.9212563037872314),
    (0.3638910949230194, -0.6443585753440857, -0.7239866852760315),
]


def test_rebuild_makes_a_scene_independent_of_the_scenes_before():
    env = gym.make(jpg.ENV_ID).unwrapped

    def episode():
        env.rebuild()
        obs, _ = env.reset(seed=HISTORY_SCENE)
        for point in HISTORY_PUSHES:
            obs, *_ = env.step(push_action(*point))
        env.step(grasp_action())  # the grasp is what left the history behind
        return obs

    first = episode()
    assert _obs_equal(first, episode())
    env.close()


def test_a_masked_array_point_is_refused_not_counted(env):
    """np.ma hides its masked values from the checks (a masked NaN reads as fine): refused."""
    env.reset(seed=0)
    point = np.ma.masked_array(np.array([np.nan, 0.0, 0.0], np.float32), mask=[True, False, False])
    with pytest.raises(TypeError, match="numpy float32 array"):
        env.step({"primitive": 0, "point": point})


def test_target_visibility_is_one_alone_and_falls_under_a_cover(env):
    from tests.sim.test_physics import block

    target = block((0.015, 0.025, 0.012), (0.02, 0.0, 0.012))
    obs, _ = env.reset(seed=0, options={"scene": [target], "target": 0})
    assert env.target_visibility(obs["mask"]) == 1.0
    cover = block((0.03, 0.02, 0.01), (0.02, 0.0, 0.034))  # resting across the target's middle
    obs, _ = env.reset(seed=0, options={"scene": [target, cover], "target": 0})
    share = env.target_visibility(obs["mask"])
    assert 0.0 < share < 0.5 and obs["mask"].sum() > 0
    obs, _, _, _, info = env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
    if info["grasp_success"]:
        assert math.isnan(env.target_visibility(obs["mask"]))
