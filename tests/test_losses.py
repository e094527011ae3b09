import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import losses


def test_focal_reduces_to_half_bce_and_down_weights_easy_examples():
    logits = jnp.array([-3.0, -0.5, 0.0, 0.7, 4.0])
    y = jnp.array([0, 1, 1, 0, 1])
    np.testing.assert_allclose(losses.focal_loss(logits, y, 0.5, 0.0), 0.5 * losses.bce(logits, y), rtol=1e-6)
    # against the formula written out
    p = 1 / (1 + np.exp(-np.asarray(logits)))
    pt = np.where(np.asarray(y) == 1, p, 1 - p)
    at = np.where(np.asarray(y) == 1, 0.25, 0.75)
    np.testing.assert_allclose(losses.focal_loss(logits, y, 0.25, 2.0), -at * (1 - pt) ** 2 * np.log(pt), rtol=1e-5)
    # an easy example (p_t = 0.98) loses far more weight than a hard one
    easy = float(losses.focal_loss(jnp.array([4.0]), jnp.array([1]), 0.5, 2.0)[0] / losses.bce(4.0, 1) / 0.5)
    hard = float(losses.focal_loss(jnp.array([-1.0]), jnp.array([1]), 0.5, 2.0)[0] / losses.bce(-1.0, 1) / 0.5)
    assert easy < 0.001 < 0.5 < hard


def test_weighted_and_smoothed_bce():
    lg, y = jnp.array([0.3, -0.2]), jnp.array([1, 0])
    w = losses.weighted_bce(lg, y, 3.0)
    b = losses.bce(lg, y)
    np.testing.assert_allclose(w, [3 * b[0], b[1]], rtol=1e-6)
    # smoothing: the loss is minimal at p = 1 - s/2, not at p = 1
    grid = jnp.linspace(-8, 8, 2001)
    best = grid[jnp.argmin(losses.smoothed_bce(grid, jnp.ones_like(grid), 0.2))]
    assert 1 / (1 + np.exp(-float(best))) == pytest.approx(0.9, abs=0.01)


def test_pairwise_auc_loss_prefers_correct_ranking():
    y = jnp.array([1, 1, 0, 0])
    good = losses.pairwise_auc_loss(jnp.array([2.0, 1.0, -1.0, -2.0]), y).mean()
    bad = losses.pairwise_auc_loss(jnp.array([-2.0, -1.0, 1.0, 2.0]), y).mean()
    assert good < bad


def test_unknown_loss():
    with pytest.raises(ValueError, match="unknown loss 'hinge'"):
        losses.make_loss("hinge")


@pytest.mark.parametrize("gamma", [0.25, 0.5, 0.9])
def test_focal_below_gamma_one_has_finite_gradients_on_confident_examples(gamma):
    # p_t rounds to 1 at these logits: the plain power's slope there is infinite, so its gradient was NaN
    logits = jnp.array([30.0, -30.0, 20.0, 0.3, -2.0])
    y = jnp.array([1, 0, 1, 0, 1])
    g = jax.grad(lambda lg: losses.focal_loss(lg, y, 0.5, gamma).sum())(logits)
    assert np.all(np.isfinite(np.asarray(g))), g
    # and the value is still the formula, -alpha_t (1 - p_t)^gamma log p_t
    lg64, y64 = np.asarray(logits, np.float64), np.asarray(y, np.float64)
    pt = np.where(y64 == 1, 1 / (1 + np.exp(-lg64)), 1 / (1 + np.exp(lg64)))
    ref = -0.5 * (1 - pt) ** gamma * np.log(pt)
    np.testing.assert_allclose(losses.focal_loss(logits, y, 0.5, gamma), ref, rtol=1e-4, atol=1e-12)
    # the same formula by the plain power has no finite gradient there: what the test guards against
    plain = jax.grad(lambda lg: (-0.5 * (1 - jnp.exp(jax.nn.log_sigmoid(lg))) ** gamma * jax.nn.log_sigmoid(lg))[0])
    assert not np.isfinite(float(plain(logits)[0]))
