"""The jitted host-callback step loop: episode logic, logs, and resume == no resume."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from jpg import rollout
from jpg.config import ConfigError, from_dict
from jpg.sac import SACConfig
from jpg.sim.env import PushGraspEnv
from tests.conftest import tiny_predictor


def _cfg(**kw):
    agent = SACConfig(hidden=(16, 16), batch_size=8, buffer_size=64, learning_starts=4)
    base = dict(total_steps=12, chunk_ticks=5, ckpt_every=1, agent=agent, tau_threshold=1.01, max_pushes=3)
    base.update(kw)
    return rollout.SACStageConfig(**base)


@pytest.fixture(scope="module")
def predictor():
    return tiny_predictor(0)


def _run(cfg, predictor, out, **kw):
    env = PushGraspEnv()
    try:
        return rollout.train(cfg, predictor, env, out, progress=False, **kw)
    finally:
        env.close()


@pytest.fixture(scope="module")
def full_and_part(tmp_path_factory, predictor):
    """For each loop (``overlap_env`` False / True): a whole run of ``_cfg`` and the folder of
    one stopped after two chunks, made once for the tests that resume it (each on a copy)."""
    made = {}
    for overlap in (False, True):
        root = tmp_path_factory.mktemp(f"overlap_{overlap}")
        cfg = _cfg(overlap_env=overlap)
        part = _run(cfg, predictor, root / "part", stop_after_chunks=2)
        assert int(part.carry.env_steps) < cfg.total_steps  # it really stopped early
        made[overlap] = (_run(cfg, predictor, root / "full"), part, root / "part")
    return made


def _part_copy(full_and_part, overlap, dest):
    import shutil

    full, part, folder = full_and_part[overlap]
    shutil.copytree(folder, dest)
    return full, part


@pytest.mark.parametrize("overlap", [False, True])
def test_resume_equals_uninterrupted(tmp_path, predictor, full_and_part, overlap):
    cfg = _cfg(overlap_env=overlap)
    full, _ = _part_copy(full_and_part, overlap, tmp_path / "part")
    resumed = _run(cfg, predictor, tmp_path / "part")
    assert resumed.episodes == full.episodes
    for a, b in zip(
        __import__("jax").tree_util.tree_leaves(full.carry), __import__("jax").tree_util.tree_leaves(resumed.carry)
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lines = (tmp_path / "part" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == full.episodes


def test_a_checkpoint_keeps_the_buffers_stored_rows_and_old_ones_still_resume(tmp_path, predictor, full_and_part):
    import jax

    from jpg import ckpt
    from jpg.workdir import SACRun

    cfg = _cfg()
    full, part = _part_copy(full_and_part, False, tmp_path / "part")
    folder = SACRun.under(tmp_path / "part").ckpt
    meta = ckpt.metadata(folder)["user"]
    stored = int(part.carry.buf.size)
    assert 0 < stored < cfg.agent.buffer_size and meta["buffer_rows"] == stored
    saved = ckpt.restore(folder)["carry"]  # the plain state: the buffer's rows as saved
    assert "h" not in saved  # a policy that sees z and P alone saves its state as before it could see more
    assert all(np.shape(x)[0] == stored for x in jax.tree_util.tree_leaves(saved["buf"]["data"]))
    # a checkpoint of the earlier layout (the whole buffer, no buffer_rows) resumes the same
    old = SACRun.under(tmp_path / "old")
    old.root.mkdir(parents=True)
    (old.root / "episodes.jsonl").write_text((tmp_path / "part" / "episodes.jsonl").read_text())
    legacy = {k: v for k, v in meta.items() if k != "buffer_rows"}
    ckpt.save(old.ckpt, meta["chunks"], {"carry": jax.device_get(part.carry)}, legacy, keep=2)
    resumed = _run(cfg, predictor, tmp_path / "old")
    assert resumed.episodes == full.episodes
    for a, b in zip(jax.tree_util.tree_leaves(full.carry), jax.tree_util.tree_leaves(resumed.carry)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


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
    latent = predictor.ae_cfg.latent_dim
    policy = rollout.make_policy(cfg, latent)
    host = rollout.PushHost(env, cfg.first_seed, cfg.max_pushes)
    enc, prob = predictor.pure_functions()
    chunk = rollout.make_chunk(cfg, policy, host, enc, prob)
    import jax

    carry = rollout.init_carry(cfg, policy.agent, latent, jax.random.PRNGKey(0))
    carry = chunk(carry, predictor.ae_params, predictor.gsp_params)
    env.close()
    assert int(carry.env_steps) == 0
    assert host.skipped == cfg.chunk_ticks - 1  # the first tick is the start
    assert int(carry.buf.size) == 0


def test_latent_reward_adds_grasp_bonus(tmp_path, predictor):
    cfg = _cfg(reward="latent", grasp_reward=7.0, total_steps=9)
    res = _run(cfg, predictor, tmp_path / "l")
    d = {k: np.asarray(v)[: int(res.carry.buf.size)] for k, v in res.carry.buf.data.items()}
    assert d["obs"].shape[1] == predictor.ae_cfg.latent_dim  # no P for the baseline
    base = np.isin(d["reward"], [-1.0, 1.0])
    bonus = np.isin(d["reward"], [6.0, 8.0])
    assert np.all(base | bonus)
    n_success = sum(e["grasp_success"] for e in res.episodes)
    assert bonus.sum() == n_success


class _ScriptedEnv:
    """An env whose observations encode a scripted P: every pixel of rgb is 255 * P.

    ``script[seed]`` lists P after the reset and after each push; ``"out"`` in place of a
    value means that push sent the target out of the workspace and out of view: the
    picture then says P = 0.9 but the mask is empty.
    """

    def __init__(self, script: dict, grasp_ok: bool = True):
        self.script, self.grasp_ok = script, grasp_ok
        self.cfg = SimpleNamespace(camera=SimpleNamespace(height=8, width=8))

    def _obs(self, p, visible=True):
        v = np.uint8(round(255 * p))
        mask = np.zeros((8, 8), np.uint8)
        mask[3:5, 3:5] = visible
        return {
            "rgb": np.full((8, 8, 3), v, np.uint8),
            "depth": np.full((8, 8), 0.6 - 0.05 * p, np.float32),  # the floor 5 P cm up (0.6 m from the camera)
            "mask": mask,
        }

    def reset(self, seed):
        self.seed, self.k = seed, 0
        return self._obs(self.script[seed][0]), {}

    def step(self, action):
        if action["primitive"] == 1:
            return None, 0.0, True, False, {"grasp_success": self.grasp_ok}
        self.k += 1
        p = self.script[self.seed][self.k]
        out = p == "out"
        return self._obs(0.9 if out else p, visible=not out), 0.0, out, False, {"target_in_workspace": not out}


_SCRIPTED_LATENT = 4


def _scripted_encode(params, rgb, depth, mask):
    """The scripted "encoder": the pixels' P, in every one of the latent's entries."""
    import jax.numpy as jnp

    p = rgb[..., 0].astype(jnp.float32).mean(axis=(1, 2))[:, None] / 255.0
    return jnp.broadcast_to(p, (rgb.shape[0], _SCRIPTED_LATENT))


def _scripted_prob(params, z):
    """The scripted "GSP": reads P back from the latent."""
    return z[:, 0]


_SCRIPTED_SCENE = SimpleNamespace(  # the scripted env's camera and push box, for a policy that sees heights
    camera=SimpleNamespace(height=8, width=8, view_m=0.26, eye_height_m=0.6),
    push=SimpleNamespace(box_m=(0.1, 0.1, 0.05)),
)


def _scripted_chunk(cfg, host):
    """The jitted chunk over a :class:`_ScriptedEnv` host (the latent is the pixels' P,
    which the "GSP" reads back), and the carry after its first run from START. The same
    functions each time: chunks whose settings match are compiled once (rollout.make_chunk)."""
    import jax

    policy = rollout.make_policy(cfg, _SCRIPTED_LATENT, aligned=False, scene=_SCRIPTED_SCENE)
    chunk = rollout.make_chunk(cfg, policy, host, _scripted_encode, _scripted_prob)
    carry = rollout.init_carry(cfg, policy.agent, _SCRIPTED_LATENT, jax.random.PRNGKey(0), policy.image_dim)
    return chunk, chunk(carry, None, None)


def _scripted_buffer(cfg, script):
    """The replay buffer's transitions (cut to its size) after one chunk over ``script``, and the host."""
    host = rollout.PushHost(_ScriptedEnv(script), cfg.first_seed, cfg.max_pushes)
    _, carry = _scripted_chunk(cfg, host)
    n = int(carry.buf.size)
    return {k: np.asarray(v)[:n] for k, v in carry.buf.data.items()}, host


def _q(x):
    """P as the scripted pixels carry it (a uint8 grey level)."""
    return np.round(np.asarray(x) * 255) / 255


@pytest.mark.parametrize("threshold, out_reward", [(0.5, -1.0), (0.7, -1.0), (0.5, -5.0)])
def test_gsp_rewards_and_terminal_transitions(threshold, out_reward):
    """Scripted P: rewards follow Eq. 2 on both sides of P(s') = reward_threshold (0.5 is
    the paper's, 0.7 this test's tau), out_reward (-1 unless set) when the target left; a transition is terminal
    when P(s') >= tau or the target left the workspace, and not when the episode is
    truncated."""

    seed0 = 2_000_000
    script = {
        seed0: [0.3, 0.6, 0.4, 0.8],  # rises above 0.5, falls, then reaches tau: terminal
        seed0 + 1: [0.9],  # P >= tau at the start: skipped
        seed0 + 2: [0.2, 0.3, "out"],  # the target leaves: terminal
        seed0 + 3: [0.1, 0.2, 0.2, 0.2, 0.2],  # truncated after max_pushes: not terminal
        seed0 + 4: [0.4, 0.4, 0.4, 0.4, 0.4],
    }
    cfg = _cfg(
        reward="gsp",
        reward_threshold=threshold,
        tau_threshold=0.7,
        max_pushes=3,
        total_steps=8,
        chunk_ticks=12,
        first_seed=seed0,
        out_reward=out_reward,
    )
    d, host = _scripted_buffer(cfg, script)
    want_p = _q([0.3, 0.6, 0.4, 0.2, 0.3, 0.1, 0.2, 0.2])
    # the view after the target left shows no target: its P is 0, not the picture's 0.9
    want_next = _q([0.6, 0.4, 0.8, 0.3, 0.0, 0.2, 0.2, 0.2])
    np.testing.assert_allclose(d["obs"][:, -1], want_p, atol=1e-6)
    np.testing.assert_allclose(d["next_obs"][:, -1], want_next, atol=1e-6)
    want_r = np.where(want_next > threshold, 1.0 + want_next - want_p, -1.0)
    want_r[4] = out_reward  # the push that lost the target
    paid = 2 if threshold == 0.5 else 1  # 0.6 is paid above 0.5, not above 0.7; 0.8 is both
    assert (want_next > threshold).sum() == paid and (want_next <= threshold).sum() == 8 - paid
    np.testing.assert_allclose(d["reward"], want_r, atol=1e-5)
    np.testing.assert_array_equal(d["done"], [0, 0, 1, 0, 1, 0, 0, 0])
    assert host.skipped == 1
    eps = host.episodes
    assert [(e["seed"], e["pushes"], e["out_of_workspace"], e["grasped"]) for e in eps] == [
        (seed0, 3, False, True),
        (seed0 + 2, 2, True, False),
    ]
    assert eps[0]["return"] == pytest.approx(float(want_r[:3].sum()), abs=1e-5)


def test_a_policy_that_sees_heights_and_position_stores_them_in_every_transition():
    """heights = 2 and position: each observation ends with the 2 x 2 grid of the push box's
    heights (the scripted floor stands 5 P cm high: P box heights), then the target's place in
    the view (at its centre: 0, 0), after the latent and P, the observation's own before the
    push and the next one's after it; the run needs the scene's camera and push box."""
    seed0 = 2_000_000
    script = {seed0: [0.2, 0.3, 0.4, 0.45], seed0 + 1: [0.1, 0.2, 0.3, 0.35]}
    cfg = _cfg(reward="gsp", heights=2, position=True, max_pushes=3, total_steps=4, chunk_ticks=8, first_seed=seed0)
    d, _ = _scripted_buffer(cfg, script)
    assert d["obs"].shape == (6, _SCRIPTED_LATENT + 1 + 4 + 2) == d["next_obs"].shape  # two episodes of 3
    before, after = [0.2, 0.3, 0.4, 0.1, 0.2, 0.3], [0.3, 0.4, 0.45, 0.2, 0.3, 0.35]
    np.testing.assert_allclose(d["obs"][:, -7], _q(before), atol=1e-6)  # P, before the heights
    np.testing.assert_allclose(d["obs"][:, -6:-2], np.repeat(np.asarray(before)[:, None], 4, 1), atol=1e-5)
    np.testing.assert_allclose(d["next_obs"][:, -6:-2], np.repeat(np.asarray(after)[:, None], 4, 1), atol=1e-5)
    np.testing.assert_allclose(d["obs"][:, -2:], 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="give the scene"):
        rollout.make_policy(cfg, _SCRIPTED_LATENT)


@pytest.mark.parametrize("name, value", [("heuristic_share", 0.0), ("still_reward", -1.0), ("skip_threshold", 0.9)])
def test_a_removed_option_is_refused_by_name(name, value):
    """Options measured and not adopted (rollout.REMOVED) are refused, whatever the value,
    with a message that says so; the reward gsp_gain is no longer a choice."""
    with pytest.raises(ConfigError, match=f"r.toml: '{name}' was removed on 2026-12-17 .not adopted; docs/results"):
        from_dict(rollout.SACStageConfig, {name: value}, source="r.toml")
    with pytest.raises(ConfigError, match="'reward' must be one of 'gsp', 'latent', got 'gsp_gain'"):
        from_dict(rollout.SACStageConfig, {"reward": "gsp_gain"})


@pytest.mark.parametrize(
    "reward, setting",
    [("gsp", {"latent_delta": 0.05}), ("gsp", {"grasp_reward": 2.0}), ("latent", {"reward_threshold": 0.7})],
)
def test_a_setting_the_reward_never_reads_is_refused(reward, setting):
    ((name, value),) = setting.items()
    with pytest.raises(ConfigError, match=f"{name} = {value} is not used by reward = '{reward}'"):
        from_dict(rollout.SACStageConfig, {"reward": reward, **setting})


@pytest.mark.parametrize("grasp_ok", [True, False])
def test_latent_grasp_bonus_is_stored_before_any_update_samples_it(grasp_ok):
    """The last push's tick grasps and stores its transition with the bonus already in
    it: after START + 3 pushes (before the END tick) the buffer holds the final reward."""

    seed0 = 2_500_000
    script = {seed0: [0.2, 0.3, 0.4, 0.5], seed0 + 1: [0.2, 0.2, 0.2, 0.2]}
    cfg = _cfg(reward="latent", grasp_reward=7.0, max_pushes=3, chunk_ticks=4, first_seed=seed0)
    host = rollout.PushHost(_ScriptedEnv(script, grasp_ok=grasp_ok), seed0, cfg.max_pushes, cfg.grasp_reward)
    chunk, carry = _scripted_chunk(cfg, host)
    assert int(carry.mode) == rollout.END and host.episodes == []  # the episode is not closed yet
    rewards = np.asarray(carry.buf.data["reward"])[: int(carry.buf.size)]
    np.testing.assert_array_equal(rewards, [1.0, 1.0, 1.0 + (7.0 if grasp_ok else 0.0)])  # the latent moved each time
    carry = chunk(carry, None, None)  # END, then the next scene's pushes
    ep = host.episodes[0]
    assert ep["grasp_success"] is grasp_ok and ep["return"] == pytest.approx(3.0 + (7.0 if grasp_ok else 0.0))
    np.testing.assert_array_equal(np.asarray(carry.buf.data["reward"])[2], rewards[2])  # no second bonus


def test_overlapped_loop_is_the_sequential_one_without_updates(tmp_path, predictor):
    """overlap_env only moves when the updates run: with none (learning never starts) the
    env sees the same calls in the same order, and the runs are the same to the bit."""
    import jax

    agent = SACConfig(hidden=(16, 16), batch_size=8, buffer_size=64, learning_starts=10_000)
    runs = [_run(_cfg(agent=agent, overlap_env=o), predictor, tmp_path / str(o)) for o in (False, True)]
    assert runs[0].episodes == runs[1].episodes and len(runs[0].episodes) >= 3
    for a, b in zip(jax.tree_util.tree_leaves(runs[0].carry), jax.tree_util.tree_leaves(runs[1].carry)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("overlap", [False, True])
def test_overlapped_updates_learn_from_the_buffer_before_the_push(overlap):
    """Sequential: a push's updates already sample its own transition. Overlapped: they run
    while the env pushes, on the buffer as it was, so the first push (empty buffer) makes none."""

    seed0 = 2_000_000
    agent = SACConfig(hidden=(16, 16), batch_size=2, buffer_size=64, learning_starts=0, updates_per_step=2)
    cfg = _cfg(agent=agent, overlap_env=overlap, chunk_ticks=2, first_seed=seed0)
    host = rollout.PushHost(_ScriptedEnv({seed0: [0.2, 0.3, 0.4, 0.5]}), seed0, cfg.max_pushes)
    chunk, carry = _scripted_chunk(cfg, host)  # START, push 1
    assert int(carry.env_steps) == 1 and int(carry.buf.size) == 1
    assert int(carry.sac.step) == (0 if overlap else 2)
    carry = chunk(carry, None, None)  # pushes 2 and 3
    assert int(carry.env_steps) == 3 and int(carry.sac.step) == (4 if overlap else 6)


def test_runs_that_differ_in_thresholds_rewards_or_learning_start_share_one_compiled_chunk(predictor):
    """tau, the reward threshold, the out-of-workspace reward and the learning start are values the chunk takes, not
    constants compiled into it (test_threshold_zero_skips_every_scene runs tau = 0 on the
    chunk compiled for tau > 1); the layers' widths are part of the computation."""
    env = PushGraspEnv()
    enc, prob = predictor.pure_functions()
    latent = predictor.ae_cfg.latent_dim
    before = set(rollout._CHUNKS)
    agent = SACConfig(hidden=(16, 16), batch_size=8, buffer_size=64, learning_starts=50)
    for kw in ({}, {"tau_threshold": 0.0}, {"reward_threshold": 0.7}, {"out_reward": -5.0}, {"agent": agent}):
        cfg = _cfg(**kw)
        rollout.make_chunk(cfg, rollout.make_policy(cfg, latent), rollout.PushHost(env, 0, 3), enc, prob)
    assert len(set(rollout._CHUNKS) - before) <= 1  # one, or none if an earlier test made it
    assert rollout._knobs(_cfg(tau_threshold=0.0, agent=agent)) == {
        "tau_threshold": 0.0,
        "reward_threshold": 0.5,
        "latent_delta": 0.02,
        "grasp_reward": 1.0,
        "out_reward": -1.0,
        "learning_starts": 50,
    }
    shared = set(rollout._CHUNKS)
    wide = _cfg(agent=SACConfig(hidden=(32, 16), batch_size=8, buffer_size=64, learning_starts=4))
    rollout.make_chunk(wide, rollout.make_policy(wide, latent), rollout.PushHost(env, 0, 3), enc, prob)
    assert len(set(rollout._CHUNKS) - shared) == 1
    env.close()


def test_the_carry_saves_h_only_where_the_policy_sees_more_than_z_and_p():
    """A checkpoint of a run whose policy sees z and P alone holds no ``h`` (the state saved
    before policies could see more, bit for bit, and such a checkpoint restores); with heights,
    ``h`` is saved and restored with its values."""
    import jax
    from flax import serialization

    from jpg.sac import SAC

    cfg = _cfg()
    agent = SAC(cfg.agent, _SCRIPTED_LATENT + 1, 3)
    plain = rollout.init_carry(cfg, agent, _SCRIPTED_LATENT, jax.random.PRNGKey(0))
    state = serialization.to_state_dict(plain)
    assert "h" not in state and list(state)[:5] == ["sac", "buf", "key", "z", "p"]
    back = serialization.from_state_dict(plain, state)
    assert back.h.shape == (0,)
    seeing = rollout.init_carry(cfg, agent, _SCRIPTED_LATENT, jax.random.PRNGKey(0), image_dim=4)
    seeing = seeing.replace(h=seeing.h + np.arange(4, dtype=np.float32))
    state = serialization.to_state_dict(seeing)
    np.testing.assert_array_equal(state["h"], [0, 1, 2, 3])
    zeroed = seeing.replace(h=seeing.h * 0)
    np.testing.assert_array_equal(serialization.from_state_dict(zeroed, state).h, [0, 1, 2, 3])
