"""The jitted host-callback step loop: episode logic, logs, and resume == no resume."""

import json

import numpy as np
import pytest

from jpg import rollout
from jpg.predictor import random_predictor
from jpg.sac import SACConfig
from jpg.sim.env import PushGraspEnv


def _cfg(**kw):
    agent = SACConfig(hidden=(16, 16), batch_size=8, buffer_size=64, learning_starts=4)
    base = dict(total_steps=12, chunk_ticks=5, ckpt_every=1, agent=agent, tau_threshold=1.01, max_pushes=3)
    base.update(kw)
    return rollout.SACStageConfig(**base)


@pytest.fixture(scope="module")
def predictor():
    return random_predictor(0)


def _run(cfg, predictor, out, **kw):
    env = PushGraspEnv()
    try:
        return rollout.train(cfg, predictor, env, out, progress=False, **kw)
    finally:
        env.close()


def test_resume_equals_uninterrupted(tmp_path, predictor):
    cfg = _cfg()
    full = _run(cfg, predictor, tmp_path / "full")
    part = _run(cfg, predictor, tmp_path / "part", stop_after_chunks=2)
    assert int(part.carry.env_steps) < cfg.total_steps  # it really stopped early
    resumed = _run(cfg, predictor, tmp_path / "part")
    assert resumed.episodes == full.episodes
    for a, b in zip(
        __import__("jax").tree_util.tree_leaves(full.carry), __import__("jax").tree_util.tree_leaves(resumed.carry)
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lines = (tmp_path / "part" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == full.episodes


def test_episode_logic_with_unreachable_threshold(tmp_path, predictor):
    """tau > 1: no scene is skipped and every episode does max_pushes pushes, then grasps."""
    cfg = _cfg(total_steps=9)
    res = _run(cfg, predictor, tmp_path / "r")
    eps = res.episodes
    assert len(eps) >= 2
    assert res.host.skipped == 0
    for e in eps:
        if not e["out_of_workspace"]:
            assert e["pushes"] == 3 and e["grasped"]
    assert [e["seed"] for e in eps] == list(range(cfg.first_seed, cfg.first_seed + len(eps)))
    buf = res.carry.buf
    assert int(buf.size) == int(res.carry.env_steps) >= 9
    # rewards follow Eq. 2 with the stored P: -1 unless P(s') > 0.5, then 1 + dP
    d = {k: np.asarray(v)[: int(buf.size)] for k, v in buf.data.items()}
    p, p_next = d["obs"][:, -1], d["next_obs"][:, -1]
    want = np.where(p_next > 0.5, 1.0 + p_next - p, -1.0)
    np.testing.assert_allclose(d["reward"], want, rtol=1e-5)
    assert np.all(d["done"] == 0)  # tau unreachable, target stayed: no terminal transition


def test_threshold_zero_skips_every_scene(tmp_path, predictor):
    """tau = 0: every scene already has P >= tau, so nothing is pushed; the loop stops at chunk end."""
    cfg = _cfg(tau_threshold=0.0, total_steps=1)
    env = PushGraspEnv()
    policy = rollout.make_policy(cfg, 128)
    host = rollout.PushHost(env, cfg.first_seed, cfg.max_pushes)
    enc, prob = predictor.pure_functions()
    chunk = rollout.make_chunk(cfg, policy, host, enc, prob)
    import jax

    carry = rollout.init_carry(cfg, policy.agent, 128, jax.random.PRNGKey(0))
    carry = chunk(carry, predictor.ae_params, predictor.gsp_params)
    env.close()
    assert int(carry.env_steps) == 0
    assert host.skipped == cfg.chunk_ticks - 1  # the first tick is the start
    assert int(carry.buf.size) == 0


def test_latent_reward_adds_grasp_bonus(tmp_path, predictor):
    cfg = _cfg(reward="latent", grasp_reward=7.0, total_steps=9)
    res = _run(cfg, predictor, tmp_path / "l")
    d = {k: np.asarray(v)[: int(res.carry.buf.size)] for k, v in res.carry.buf.data.items()}
    assert d["obs"].shape[1] == 128  # no P for the baseline
    base = np.isin(d["reward"], [-1.0, 1.0])
    bonus = np.isin(d["reward"], [6.0, 8.0])
    assert np.all(base | bonus)
    n_success = sum(e["grasp_success"] for e in res.episodes)
    assert bonus.sum() == n_success
