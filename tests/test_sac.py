"""SAC: the squashed log-probability, the target update, learning a known bandit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import replay, sac
from jpg.config import ConfigError, from_dict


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


def _head(params, i):
    """Head ``i``'s parameters, as a lone :class:`sac.QNet` takes them."""
    (inner,) = params.values()  # the vmapped QNet's scope
    return jax.tree_util.tree_map(lambda x: x[i], inner)


def _perturb_head(params, i, by):
    return jax.tree_util.tree_map(lambda x: x.at[i].add(by), params)


def test_critic_ensemble_is_two_separately_parametrised_qnets():
    agent = _agent()
    state = agent.init(jax.random.key(0))
    b = _batch(jax.random.key(1), 5)
    q = agent.critic_net.apply({"params": state.critic}, b["obs"], b["action"])
    assert q.shape == (2, 5)
    # every parameter is stacked, one slice per head, and the ensemble's output i is a
    # plain QNet applied with slice i (not one head broadcast, not shared weights)
    for leaf in jax.tree_util.tree_leaves(state.critic):
        assert leaf.shape[0] == 2
    qnet = sac.QNet(tuple(agent.cfg.hidden))
    for i in range(2):
        alone = qnet.apply({"params": _head(state.critic, i)}, b["obs"], b["action"])
        np.testing.assert_allclose(q[i], alone, rtol=1e-6, atol=1e-6)
    # changing head 0's parameters changes its Q values and leaves head 1's exactly as they were
    q2 = agent.critic_net.apply({"params": _perturb_head(state.critic, 0, 0.05)}, b["obs"], b["action"])
    assert np.abs(np.asarray(q2[0] - q[0])).min() > 1e-3
    np.testing.assert_array_equal(q2[1], q[1])


def test_critic_heads_are_trained_each_on_its_own_loss():
    """The critic loss is a sum of one MSE per head: head 1's update cannot depend on head 0."""
    agent = _agent()
    state = agent.init(jax.random.key(0))
    batch, key = _batch(jax.random.key(1), 8), jax.random.key(2)
    # the same state but for head 0 of the online critic (the targets stay the same)
    other = state.replace(critic=_perturb_head(state.critic, 0, 0.05))
    update = jax.jit(agent.update)
    new, _ = update(state, batch, key)
    new_other, _ = update(other, batch, key)
    for i in range(2):
        moved = [
            np.abs(np.asarray(n - o)).max()
            for n, o in zip(
                jax.tree_util.tree_leaves(_head(new.critic, i)), jax.tree_util.tree_leaves(_head(state.critic, i))
            )
        ]
        assert max(moved) > 1e-5, i  # each head is trained
    for n, o in zip(
        jax.tree_util.tree_leaves(_head(new.critic, 1)), jax.tree_util.tree_leaves(_head(new_other.critic, 1))
    ):
        np.testing.assert_allclose(n, o, rtol=0, atol=1e-7)
    diff0 = [
        np.abs(np.asarray(n - o - 0.05)).max()
        for n, o in zip(
            jax.tree_util.tree_leaves(_head(new_other.critic, 0)), jax.tree_util.tree_leaves(_head(new.critic, 0))
        )
    ]
    assert max(diff0) > 1e-7  # head 0's own update did change with its parameters
    # after several updates the two heads are still two different networks
    for k in range(3, 8):
        new, _ = update(new, _batch(jax.random.key(k), 8), jax.random.key(100 + k))
    q = np.asarray(agent.critic_net.apply({"params": new.critic}, batch["obs"], batch["action"]))
    assert np.abs(q[0] - q[1]).min() > 1e-4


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


def test_act_is_tanh_of_the_actor_mean_or_of_the_keyed_sample():
    agent = _agent()
    state = agent.init(jax.random.key(0))
    obs = jnp.concatenate([jax.random.normal(jax.random.key(5), (6, 4)), jnp.ones((1, 4)) * 30.0])
    a1, a2 = agent.act(state.actor, obs), agent.act(state.actor, obs)
    np.testing.assert_array_equal(a1, a2)
    mean, log_std = agent.actor_net.apply({"params": state.actor}, obs)
    assert a1.shape == (7, 3)
    np.testing.assert_allclose(a1, np.tanh(np.asarray(mean, np.float64)), rtol=1e-5, atol=1e-6)
    # with a key: tanh of mean + std * the key's own standard normal draw
    key = jax.random.key(3)
    s = agent.act(state.actor, obs, key)
    u = np.asarray(mean, np.float64) + np.exp(np.asarray(log_std, np.float64)) * np.asarray(
        jax.random.normal(key, mean.shape), np.float64
    )
    assert s.shape == (7, 3)
    np.testing.assert_allclose(s, np.tanh(u), rtol=1e-5, atol=1e-5)
    assert not np.allclose(s[:6], a1[:6], atol=1e-3)


def _ref_squashed_log_prob(u, mean, log_std):
    """float64 reference; log(1 - tanh(u)^2) = log(sech(u)^2) = log 4 - 2|u| - 2 log1p(exp(-2|u|))."""
    u, m, ls = (np.asarray(x, np.float64) for x in (u, mean, log_std))
    z = (u - m) / np.exp(ls)
    jac = math.log(4.0) - 2 * np.abs(u) - 2 * np.log1p(np.exp(-2 * np.abs(u)))
    return np.sum(-0.5 * z**2 - ls - 0.5 * math.log(2 * math.pi) - jac, axis=-1)


@pytest.mark.parametrize(
    "mean, log_std",
    [
        ([[0.3, -1.2, 2.0], [0.0, 0.5, -0.7]], [[-0.5, 0.2, -1.0], [0.0, -2.0, 0.3]]),
        ([[40.0, -35.0, 12.0]], [[-4.0, -3.0, -5.0]]),  # saturated: tanh(u) is +-1 in float32
    ],
)
def test_sample_action_log_prob_is_that_of_its_own_u(mean, log_std):
    mean, log_std = jnp.array(mean), jnp.array(log_std)
    key = jax.random.key(7)
    a, logp = sac.sample_action(key, mean, log_std)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    np.testing.assert_allclose(a, np.tanh(np.asarray(u, np.float64)), rtol=1e-6, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(logp)))
    ref = _ref_squashed_log_prob(u, mean, log_std)
    np.testing.assert_allclose(logp, ref, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(sac.squashed_log_prob(u, mean, log_std), ref, rtol=1e-5, atol=1e-3)


def test_redq_ensemble_targets_a_random_subset_and_the_actor_the_mean():
    """critics = 5, critic_subset = 2, layer_norm: five stacked Q-nets with LayerNorm; the TD
    target is the min over two of the targets drawn per update (another key, another pair),
    and the actor ascends the mean of all five (with the two equal: the min, as SAC)."""
    agent = _agent(critics=5, critic_subset=2, layer_norm=True)
    state = agent.init(jax.random.key(0))
    assert all(leaf.shape[0] == 5 for leaf in jax.tree_util.tree_leaves(state.critic))
    assert (
        "LayerNorm_0" in state.critic["VmapQNet_0"]
        and "LayerNorm_0" not in jax.eval_shape(_agent().init, jax.random.key(0)).critic["VmapQNet_0"]
    )
    b = _batch(jax.random.key(1), 8)
    # make the targets' heads far apart, so which pair the min is over shows in the critic loss
    spread = jax.tree_util.tree_map(
        lambda x: x * jnp.arange(1, 6, dtype=x.dtype).reshape((5,) + (1,) * (x.ndim - 1)), state.target
    )
    state = state.replace(target=spread)
    update = jax.jit(agent.update)
    losses = {float(update(state, b, jax.random.key(k))[1]["critic_loss"]) for k in range(8)}
    assert len(losses) > 1  # the subset changes with the key
    same = {float(update(state, b, jax.random.key(3))[1]["critic_loss"]) for _ in range(2)}
    assert len(same) == 1  # and only with it
    # the actor's loss is -mean over the five heads (+ alpha log pi): recompute it by hand
    new, m = update(state, b, jax.random.key(4))

    @jax.jit
    def by_hand(actor, critic, log_alpha):
        k_pi = jax.random.split(jax.random.key(4))[1]
        a, logp = sac.sample_action(k_pi, *agent.dist(actor, b["obs"]))
        q_all = agent.critic_net.apply({"params": critic}, b["obs"], a)
        return jnp.mean(jnp.exp(log_alpha) * logp - jnp.mean(q_all, axis=0))

    want = by_hand(state.actor, new.critic, state.log_alpha)
    np.testing.assert_allclose(float(m["actor_loss"]), float(want), rtol=1e-5)
    with pytest.raises(ConfigError, match=r"critic_subset \(3\) cannot exceed critics \(2\)"):
        from_dict(sac.SACConfig, {"critic_subset": 3})
