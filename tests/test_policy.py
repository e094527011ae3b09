"""jpg.policy: the push policy's frame, its checkpoint (actor, critic) and the shipped policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import ckpt
from jpg import policy as policy_lib
from jpg.sac import SACConfig


def _policy_and_state(seed=0, uses_p=True):
    pol = policy_lib.Policy.create(
        SACConfig(hidden=(32, 32), seed=seed), uses_p, "world", False, np.zeros(8), np.ones(8)
    )
    return pol, pol.agent.init(jax.random.PRNGKey(seed))


def test_from_world_inverts_to_world():
    # a turned frame (the target action frame of an aligned autoencoder)
    pol = policy_lib.Policy.create(SACConfig(hidden=(32, 32)), True, "target", True, np.zeros(8), np.ones(8))
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.7, 0.7, (50, 3)).astype(np.float32)  # inside the turned box: no clipping either way
    for theta in (0.0, 0.4, -1.2, 2.9):
        back = pol.from_world(pol.to_world(jnp.asarray(a), jnp.float32(theta)), jnp.float32(theta))
        np.testing.assert_allclose(np.asarray(back), a, atol=1e-6)
    corner = pol.from_world(jnp.asarray([[1.0, 1.0, 1.0]]), jnp.float32(np.pi / 4))
    assert np.all(np.abs(np.asarray(corner)) <= 1.0)  # a corner of the world's box, clipped into the policy's
    mask = np.zeros((16, 16), bool)
    for i in range(3, 13):  # a long diagonal target: a frame turned away from the world's
        mask[i, i - 1 : i + 2] = True
    assert abs(float(pol.frame(jnp.asarray(mask)))) > 0.1


def test_point_is_the_mean_without_a_key_and_a_sample_with_one():
    pol, state = _policy_and_state()
    z, mask = np.linspace(-1, 1, 8).astype(np.float32), np.zeros((8, 8), bool)
    point = pol.point(state.actor)
    mean = point(z, 0.3, mask)
    np.testing.assert_array_equal(mean, pol.greedy(state.actor)(z, 0.3, mask))
    key = jax.random.PRNGKey(3)
    sampled = point(z, 0.3, mask, key)
    np.testing.assert_array_equal(sampled, point(z, 0.3, mask, key))  # the key decides it
    assert np.abs(sampled - mean).max() > 1e-3 and sampled.dtype == np.float32 and np.all(np.abs(sampled) <= 1)


def test_critic_saved_and_loaded_beside_the_actor(tmp_path):
    pol, state = _policy_and_state()
    policy_lib.save(tmp_path / "with", pol, state.actor, 7, critic=state.critic)
    got = policy_lib.load_critic(tmp_path / "with")
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.device_get(state.critic))
    _, actor = policy_lib.load(tmp_path / "with")  # the actor loads as before
    jax.tree_util.tree_map(np.testing.assert_array_equal, actor, jax.device_get(state.actor))
    policy_lib.save(tmp_path / "old", pol, state.actor, 7, {"env_steps": 70})  # the actor only
    with pytest.raises(ckpt.CheckpointError, match="actor only"):
        policy_lib.load_critic(tmp_path / "old")


def test_load_without_a_folder_is_the_shipped_policy():
    from jpg import weights

    pol, actor = policy_lib.load()
    same, actor2 = policy_lib.load(weights.POLICY)
    assert policy_lib.SHIPPED == weights.POLICY and pol.settings() == same.settings()
    jax.tree_util.tree_map(np.testing.assert_array_equal, actor, actor2)
    assert pol.uses_p and policy_lib.load_critic() is not None
    with pytest.raises(ValueError, match="the shipped weights hold the policy 'ours' only"):
        policy_lib.pusher(run="sac_no_gsp")
