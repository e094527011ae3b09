"""Classification metrics in JAX: accuracy, F1, AUC-ROC, expected calibration error.

``labels`` are (N,) in {0, 1}; ``probs`` are (N,) predicted P(success). All are pure
and jittable; they agree with scikit-learn's ``accuracy_score``, ``f1_score`` and
``roc_auc_score`` (the tests check it on random inputs, ties included).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def accuracy(labels, probs, threshold: float = 0.5) -> jax.Array:
    y = jnp.asarray(labels).astype(bool)
    return jnp.mean((jnp.asarray(probs) >= threshold) == y)


def f1(labels, probs, threshold: float = 0.5) -> jax.Array:
    """F1 of the positive class; 0 when there are no predicted and no true positives."""
    y = jnp.asarray(labels).astype(bool)
    pred = jnp.asarray(probs) >= threshold
    tp = jnp.sum(pred & y)
    fp = jnp.sum(pred & ~y)
    fn = jnp.sum(~pred & y)
    denom = 2 * tp + fp + fn
    return jnp.where(denom > 0, 2 * tp / jnp.maximum(denom, 1), 0.0)


def auc_roc(labels, probs) -> jax.Array:
    """Area under the ROC curve: the chance that a random success outranks a random
    failure (ties count half), by the Mann-Whitney U statistic. NaN with one class only,
    and NaN when any score is NaN (a NaN has no rank; sorting would put it last and count
    it as beating every failure).

    Computed as the mean, over the successes, of the fraction of failures each one
    outranks. Every count is an index below N, exact in float32, and every averaged term
    lies in [0, 1], so nothing overflows (int32 ``n_pos * (n_pos + 1)`` did past ~46k
    successes) and there is no cancellation between large rank sums."""
    y = jnp.asarray(labels).astype(bool)
    p = jnp.asarray(probs, jnp.float32)
    n_pos = jnp.sum(y)
    n_neg = y.shape[0] - n_pos
    neg_sorted = jnp.sort(jnp.where(y, jnp.inf, p))  # the failures' scores, then +inf padding
    below = jnp.searchsorted(neg_sorted, p, side="left")  # failures scored strictly lower
    upto = jnp.minimum(jnp.searchsorted(neg_sorted, p, side="right"), n_neg)  # ... or equal
    wins = (below + upto) / 2.0  # strictly lower, plus half the ties
    frac = wins / jnp.maximum(n_neg, 1).astype(wins.dtype)
    auc = jnp.sum(jnp.where(y, frac, 0.0)) / jnp.maximum(n_pos, 1).astype(wins.dtype)
    return jnp.where((n_pos > 0) & (n_neg > 0) & ~jnp.any(jnp.isnan(p)), auc, jnp.nan)


def reliability(labels, probs, bins: int = 10) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per equal-width bin of predicted probability: (mean prediction, observed success
    rate, count). Empty bins have count 0 (and NaN means)."""
    y = jnp.asarray(labels, jnp.float32)
    p = jnp.asarray(probs, jnp.float32)
    idx = jnp.clip((p * bins).astype(jnp.int32), 0, bins - 1)
    count = jnp.zeros(bins).at[idx].add(1.0)
    sum_p = jnp.zeros(bins).at[idx].add(p)
    sum_y = jnp.zeros(bins).at[idx].add(y)
    safe = jnp.maximum(count, 1)
    nan = jnp.full(bins, jnp.nan)
    return jnp.where(count > 0, sum_p / safe, nan), jnp.where(count > 0, sum_y / safe, nan), count


def expected_calibration_error(labels, probs, bins: int = 10) -> jax.Array:
    """ECE: the count-weighted mean |observed rate - mean prediction| over the bins."""
    mean_p, rate, count = reliability(labels, probs, bins)
    gap = jnp.where(count > 0, jnp.abs(rate - mean_p), 0.0)
    return jnp.sum(gap * count) / jnp.maximum(jnp.sum(count), 1)


def summary(labels, probs, threshold: float = 0.5) -> dict[str, float]:
    """accuracy, f1, auc and ece as Python floats."""
    return {
        "accuracy": float(accuracy(labels, probs, threshold)),
        "f1": float(f1(labels, probs, threshold)),
        "auc": float(auc_roc(labels, probs)),
        "ece": float(expected_calibration_error(labels, probs)),
    }
