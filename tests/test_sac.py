"""SAC: the squashed log-probability, the target update, learning a known bandit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import replay, sac


def test_squashed_log_prob_matches_change_of_variables():
    key = jax.random.key(0)
    mean = jnp.array([[0.3, -1.2, 2.0]])
    log_std = jnp.array([[-0.5, 0.2, -1.0]])
    u = mean + jnp.exp(log_std) * jax.random.normal(key, (1000, 3))
    a = np.tanh(np.asarray(u, np.float64))
    # reference: the Gaussian density of atanh(a) times |d atanh(a) / da| = 1 / (1 - a^2), per dim
    m, s = np.asarray(mean, np.float64), np.exp(np.asarray(log_std, np.float64))
    x = np.arctanh(np.clip(a, -1 + 1e-15, 1 - 1e-15))
    ref = np.sum(-0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * math.log(2 * math.pi) - np.log1p(-(a**2)), axis=-1)
    got = np.asarray(sac.squashed_log_prob(u, mean, log_std), np.float64)
    ok = np.abs(a).max(axis=-1) < 0.999  # float64 reference loses digits next to +-1
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-4, atol=1e-3)


def test_squashed_density_integrates_to_one_and_matches_samples():
    """1-D: exp(log pi(a)) over a grid integrates to 1 and matches a Monte-Carlo histogram."""
    mean, log_std = jnp.array([[0.7]]), jnp.array([[0.1]])
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 200_001)
    u = np.arctanh(a)[:, None].astype(np.float32)
    dens = np.exp(np.asarray(sac.squashed_log_prob(jnp.asarray(u), mean, log_std), np.float64))
    assert np.trapezoid(dens, a) == pytest.approx(1.0, abs=2e-3)
    samples, _ = sac.sample_action(
        jax.random.key(1), jnp.broadcast_to(mean, (200_000, 1)), jnp.broadcast_to(log_std, (200_000, 1))
    )
    hist, edges = np.histogram(np.asarray(samples)[:, 0], bins=20, range=(-1, 1), density=True)
    centres = (edges[:-1] + edges[1:]) / 2
    u_c = np.arctanh(centres)[:, None].astype(np.float32)
    at_centres = np.exp(np.asarray(sac.squashed_log_prob(jnp.asarray(u_c), mean, log_std)))
    inner = slice(1, -1)  # the end bins hold a steep part of the density
    np.testing.assert_allclose(hist[inner], at_centres[inner], rtol=0.08, atol=0.02)


def test_log1m_tanh_sq_is_stable():
    u = jnp.array([-50.0, -5.0, 0.0, 3.0, 50.0])
    got = np.asarray(sac.log1m_tanh_sq(u))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[1:4], np.log(1 - np.tanh(np.array([-5.0, 0.0, 3.0])) ** 2), rtol=1e-4)


def _agent(obs_dim=4, act_dim=3, **kw):
    cfg = sac.SACConfig(hidden=(32, 32), batch_size=8, **kw)
    return sac.SAC(cfg, obs_dim, act_dim)


def _batch(key, n, obs_dim=4, act_dim=3):
    k = jax.random.split(key, 4)
    return {
        "obs": jax.random.normal(k[0], (n, obs_dim)),
        "action": jnp.tanh(jax.random.normal(k[1], (n, act_dim))),
        "reward": jax.random.normal(k[2], (n,)),
        "next_obs": jax.random.normal(k[3], (n, obs_dim)),
        "done": jnp.zeros(n),
    }


def test_polyak_formula():
    t = {"w": jnp.array([1.0, 2.0])}
    o = {"w": jnp.array([3.0, -2.0])}
    np.testing.assert_allclose(sac.polyak(t, o, 0.25)["w"], [1.5, 1.0])


def test_update_moves_target_by_tau_towards_new_critic():
    agent = _agent(tau=0.1)
    state = agent.init(jax.random.key(0))
    # make the target differ from the critic, so the formula is visible
    state = state.replace(target=jax.tree_util.tree_map(lambda x: x + 1.0, state.target))
    new, _ = jax.jit(agent.update)(state, _batch(jax.random.key(1), 8), jax.random.key(2))
    want = jax.tree_util.tree_map(lambda t, c: 0.9 * t + 0.1 * c, state.target, new.critic)
    for w, g, c in zip(
        jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(new.target), jax.tree_util.tree_leaves(new.critic)
    ):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
        assert not np.allclose(g, c)  # not a hard copy
    assert int(new.step) == 1


def test_critic_ensemble_has_two_independent_heads():
    agent = _agent()
    state = agent.init(jax.random.key(0))
    b = _batch(jax.random.key(1), 5)
    q = agent.critic_net.apply({"params": state.critic}, b["obs"], b["action"])
    assert q.shape == (2, 5)
    assert not np.allclose(q[0], q[1])


def test_temperature_falls_when_entropy_exceeds_target():
    """A fresh policy (std ~ 1) has entropy far above -3: alpha must decrease."""
    agent = _agent()
    state = agent.init(jax.random.key(0))
    new, m = jax.jit(agent.update)(state, _batch(jax.random.key(1), 8), jax.random.key(2))
    assert float(new.log_alpha) < float(state.log_alpha)
    assert float(m["alpha"]) < 1.0


def test_sac_learns_a_continuous_bandit():
    """One step, reward peaks at a known action: the mean action must land near it."""
    best = jnp.array([0.5, -0.3, 0.2])
    cfg = sac.SACConfig(hidden=(64, 64), learning_rate=1e-3, batch_size=128, learning_starts=0)
    agent = sac.SAC(cfg, 2, 3)
    obs = jnp.array([1.0, 0.0])
    buf = replay.init(10_000, sac.transition_example(2, 3))

    def reward(a):
        return 1.0 - jnp.sum((a - best) ** 2) * 4.0

    @jax.jit
    def chunk(state, buf, key):
        def body(carry, key):
            state, buf = carry
            ka, ku = jax.random.split(key)
            a = agent.act(state.actor, obs, ka)
            t = {"obs": obs, "action": a, "reward": reward(a), "next_obs": obs, "done": jnp.ones(())}
            buf = replay.add(buf, t)
            state, m = agent.update_many(state, buf, ku, 1)
            return (state, buf), m["q"]

        (state, buf), q = jax.lax.scan(body, (state, buf), jax.random.split(key, 500))
        return state, buf

    state = agent.init(jax.random.key(0))
    key = jax.random.key(1)
    for _ in range(6):  # 3,000 updates
        key, k = jax.random.split(key)
        state, buf = chunk(state, buf, k)
    mean_action = np.asarray(agent.act(state.actor, obs))
    np.testing.assert_allclose(mean_action, np.asarray(best), atol=0.1)
    assert int(state.step) == 3000


def test_act_is_deterministic_without_key_and_in_range():
    agent = _agent()
    state = agent.init(jax.random.key(0))
    obs = jnp.ones((7, 4)) * 30.0
    a1, a2 = agent.act(state.actor, obs), agent.act(state.actor, obs)
    np.testing.assert_array_equal(a1, a2)
    s = agent.act(state.actor, obs, jax.random.key(3))
    assert s.shape == (7, 3) and np.all(np.abs(np.asarray(s)) <= 1.0)
