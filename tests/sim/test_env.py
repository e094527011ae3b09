"""The gymnasium surface of jpg/PushGrasp-v0: spaces, determinism, episode rules, bad input."""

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
    if info["grasp_success"]:
        assert info["num_blocks"] == 10 and obs["mask"].sum() == 0


def test_truncated_after_max_pushes_plus_one(env):
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for i in range(5):
        _, _, terminated, truncated, info = env.step(push_action(*rng.uniform(-1, 1, 3)))
        if terminated:
            pytest.skip("the target left the workspace before the limit (seed-dependent)")
        assert not truncated and info["num_pushes"] == i + 1
    _, _, terminated, truncated, info = env.step(push_action(0.0, 0.0, 0.0))
    assert truncated and not terminated
    assert info["push_refused"] and info["num_pushes"] == 5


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
    ],
)
def test_bad_reset_options(env, options, exc, words):
    with pytest.raises(exc, match=words):
        env.reset(seed=0, options=options)
    obs, info = env.reset(seed=0, options={"scene": [GOOD_BLOCK]})
    assert info["num_blocks"] == 1 and obs["mask"].sum() > 0


def test_bad_scene_toml_in_make(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text("[blocks]\ncount = 'eleven'\n")
    with pytest.raises(ConfigError, match="blocks.count.*integer"):
        gym.make(jpg.ENV_ID, scene=str(p))
    p.write_text("[camera]\nfisheye = true\n")
    with pytest.raises(ConfigError, match="camera.fisheye.*not a known key"):
        gym.make(jpg.ENV_ID, scene=p)
