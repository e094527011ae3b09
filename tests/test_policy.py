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


def _heights_policy(grid=4, frame="target", aligned=True):
    heights = policy_lib.Heights(grid, (8.0, 8.0), 0.6, 0.05)
    pol = policy_lib.Policy.create(SACConfig(hidden=(16, 16)), True, frame, aligned, np.zeros(8), np.ones(8), heights)
    return pol, pol.agent.init(jax.random.PRNGKey(0))


def _scene_with_block(side: str) -> tuple[np.ndarray, np.ndarray]:
    """A 32 x 32 depth image of the bare floor (0.6 m below the camera) with a 3 cm block 6
    pixels to one side of a square target at the centre, and the target's mask."""
    depth = np.full((32, 32), 0.6, np.float32)
    mask = np.zeros((32, 32), np.uint8)
    mask[14:18, 14:18] = 1
    depth[14:18, 14:18] = 0.58  # the target, 2 cm high
    rows, cols = {"right": (slice(14, 18), slice(21, 24)), "up": (slice(7, 10), slice(14, 18))}[side]
    depth[rows, cols] = 0.57
    return depth, mask


def test_heights_read_the_push_box_in_the_policys_frame():
    """The grid's cells are the box's bands from its top and from its left, in the policy's
    frame, in units of the box's height: a block right of the target lights the right-hand
    middle cells; in a frame turned a quarter turn, the same block is at the frame's top, where
    the policy's +y push point lands in the world."""
    pol, _ = _heights_policy(grid=4, frame="world", aligned=False)
    depth, mask = _scene_with_block("right")
    h = np.asarray(pol.image_features(depth, mask)).reshape(4, 4)
    np.testing.assert_allclose(h[1:3, 3], 0.03 / 0.05, atol=1e-5)  # the block, right of centre
    np.testing.assert_allclose(h[1:3, 1:3], 0.02 / 0.05, atol=1e-5)  # the target itself
    assert np.all(h[0] < 1e-5) and np.all(h[3] < 1e-5) and np.all(h[:, 0] < 1e-5)  # floor elsewhere
    from jpg import view

    turned = np.asarray(view.height_grid(jnp.asarray(depth), mask, jnp.float32(np.pi / 2), 4, (8.0, 8.0), 0.6))
    # turned by theta, the frame's +y is world (sin, cos) (jpg.view.aligned_to_world): world +x here
    np.testing.assert_allclose(turned[0, 1:3], 0.03, atol=1e-5)
    assert turned[1:3, 3].max() < 0.021  # no block to its right any more
    up_depth, _ = _scene_with_block("up")
    up = np.asarray(pol.image_features(up_depth, mask)).reshape(4, 4)
    np.testing.assert_allclose(up[0, 1:3], 0.03 / 0.05, atol=1e-5)  # up the image is the box's top


def test_a_policy_that_sees_heights_needs_the_depth_and_keeps_them_through_a_checkpoint(tmp_path):
    pol, state = _heights_policy()
    assert pol.agent.obs_dim == 8 + 1 + 16
    depth, mask = _scene_with_block("right")
    z = np.linspace(-1, 1, 8).astype(np.float32)
    greedy = pol.greedy(state.actor)
    with pytest.raises(ValueError, match="give the observation's depth"):
        greedy(z, 0.3, mask)
    with pytest.raises(ValueError, match=r"give h \(Policy.image_features\)"):
        pol.features(jnp.asarray(z), 0.3)
    point = greedy(z, 0.3, mask, depth)
    # the heights change what it does: the same latent and P beside another scene's heights
    other, _ = _scene_with_block("up")
    assert np.abs(point - greedy(z, 0.3, mask, other)).max() > 1e-4
    policy_lib.save(tmp_path / "p", pol, state.actor, 3)
    back, actor = policy_lib.load(tmp_path / "p")
    assert back.heights == pol.heights and back.agent.obs_dim == pol.agent.obs_dim
    np.testing.assert_array_equal(back.greedy(actor)(z, 0.3, mask, depth), point)
    meta = ckpt.metadata(tmp_path / "p")["user"]
    assert (
        "heights" not in policy_lib.Policy.create(SACConfig(), True, "world", False, np.zeros(8), np.ones(8)).settings()
    )
    meta["policy"]["heights"]["grid"] = 0  # a tampered grid is refused by name
    ckpt.save(tmp_path / "bad", 3, ckpt.restore(tmp_path / "p"), meta, keep=1)
    with pytest.raises(ckpt.CheckpointError, match="policy.heights.grid"):
        policy_lib.load(tmp_path / "bad")


def test_position_says_where_the_target_is_in_the_view_in_the_policys_frame(tmp_path):
    """A target in the view's right-hand half, near its edge, is at x > 0.5 in the world's frame
    and, turned a quarter turn, at the frame's +y (world_to_aligned); with heights as well, the
    position follows the grid; the setting survives a checkpoint."""
    from jpg import view

    mask = np.zeros((32, 32), np.uint8)
    mask[14:18, 26:30] = 1  # centroid at row 15.5 (the middle), column 27.5
    pos = np.asarray(view.view_position(jnp.asarray(mask), jnp.float32(0.0)))
    np.testing.assert_allclose(pos, [(27.5 - 15.5) / 16, 0.0], atol=1e-6)
    turned = np.asarray(view.view_position(jnp.asarray(mask), jnp.float32(np.pi / 2)))
    np.testing.assert_allclose(turned, [0.0, (27.5 - 15.5) / 16], atol=1e-6)
    want = np.asarray(view.world_to_aligned(np.array([0.75, 0.0, 0.0]), np.pi / 2))[:2]
    np.testing.assert_allclose(turned, want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(view.view_position(jnp.zeros((32, 32)), jnp.float32(0.3))), 0.0)
    heights = policy_lib.Heights(2, (8.0, 8.0), 0.6, 0.05)
    pol = policy_lib.Policy.create(
        SACConfig(hidden=(16, 16)), True, "world", False, np.zeros(8), np.ones(8), heights, True
    )
    assert pol.image_dim == 4 + 2 and pol.agent.obs_dim == 8 + 1 + 6
    depth = np.full((32, 32), 0.6, np.float32)
    feats = np.asarray(pol.image_features(depth, mask))
    np.testing.assert_allclose(feats[4:], pos, atol=1e-6)
    state = pol.agent.init(jax.random.PRNGKey(0))
    policy_lib.save(tmp_path / "pos", pol, state.actor, 1)
    back, _ = policy_lib.load(tmp_path / "pos")
    assert back.position and back.image_dim == 6
    meta = ckpt.metadata(tmp_path / "pos")["user"]
    meta["policy"]["position"] = "yes"
    ckpt.save(tmp_path / "bad", 1, ckpt.restore(tmp_path / "pos"), meta, keep=1)
    with pytest.raises(ckpt.CheckpointError, match="policy.position"):
        policy_lib.load(tmp_path / "bad")
    # the position alone is read off the mask: no depth needed
    only = policy_lib.Policy.create(
        SACConfig(hidden=(16, 16)), True, "world", False, np.zeros(8), np.ones(8), None, True
    )
    a = only.greedy(only.agent.init(jax.random.PRNGKey(0)).actor)(np.zeros(8, np.float32), 0.5, mask)
    assert a.shape == (3,) and np.all(np.abs(a) <= 1)
