"""Binary classification losses on logits, per example (the caller takes the mean).

All take ``logits`` (N,) and ``labels`` (N,) in {0, 1} and return (N,) losses, except
:func:`pairwise_auc_loss`, which ranks pairs and returns one value per positive.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jpg.configs import LOSSES  # the names live with the config layer


def bce(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Binary cross-entropy."""
    logits = jnp.asarray(logits, jnp.float32)
    return optax.sigmoid_binary_cross_entropy(logits, jnp.asarray(labels, logits.dtype))


def weighted_bce(logits: jax.Array, labels: jax.Array, pos_weight: float) -> jax.Array:
    """Cross-entropy with positives weighted ``pos_weight`` (e.g. n_neg / n_pos)."""
    y = labels.astype(logits.dtype)
    return bce(logits, y) * jnp.where(y > 0.5, pos_weight, 1.0)


def smoothed_bce(logits: jax.Array, labels: jax.Array, smoothing: float) -> jax.Array:
    """Cross-entropy against labels pulled towards 0.5 by ``smoothing``."""
    y = labels.astype(logits.dtype) * (1.0 - smoothing) + 0.5 * smoothing
    return bce(logits, y)


def focal_loss(logits: jax.Array, labels: jax.Array, alpha: float = 0.5, gamma: float = 2.0) -> jax.Array:
    """Focal loss, -alpha_t (1 - p_t)^gamma log p_t (Lin et al. 2017, Eq. 5).

    alpha weighs the positives (1 - alpha the negatives); gamma = 0 and alpha = 0.5 give
    half the cross-entropy. Computed from logits for stability.

    For 0 < gamma < 1 the modulating factor is ``exp(gamma log(1 - p_t))`` with ``log(1 -
    p_t)`` taken from the logits: ``(1 - p_t) ** gamma`` has an infinite slope where ``p_t``
    rounds to 1, and its gradient is NaN there (a confident example made every gradient NaN
    within one epoch). For gamma >= 1 the power's slope is finite, and it stays as it is
    (the bits of every recipe's GSP).
    """
    y = labels.astype(logits.dtype)
    log_p = jax.nn.log_sigmoid(logits)
    log_not_p = jax.nn.log_sigmoid(-logits)
    log_pt = y * log_p + (1 - y) * log_not_p
    alpha_t = y * alpha + (1 - y) * (1 - alpha)
    if 0 < gamma < 1:
        modulating = jnp.exp(gamma * (y * log_not_p + (1 - y) * log_p))
    else:
        modulating = (1 - jnp.exp(log_pt)) ** gamma
    return -alpha_t * modulating * log_pt


def pairwise_auc_loss(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """A smooth surrogate of 1 - AUC: mean softplus(s_neg - s_pos) over positive-negative pairs.

    Returns (N,) where each positive carries its mean over the negatives and the
    negatives carry 0, so that ``.mean()`` is proportional to the pairwise loss.
    """
    y = labels.astype(bool)
    diff = logits[None, :] - logits[:, None]  # [i, j] = s_j - s_i
    pair = y[:, None] & ~y[None, :]  # i positive, j negative
    per = jnp.where(pair, jax.nn.softplus(diff), 0.0).sum(1)
    n_neg = jnp.maximum((~y).sum(), 1)
    return per / n_neg


def make_loss(name: str, *, alpha: float = 0.5, gamma: float = 2.0, pos_weight: float = 1.0, smoothing: float = 0.1):
    """The per-example loss ``(logits, labels) -> (N,)`` called ``name`` (one of LOSSES)."""
    if name == "focal":
        return lambda lg, y: focal_loss(lg, y, alpha, gamma)
    if name == "bce":
        return bce
    if name == "weighted_bce":
        return lambda lg, y: weighted_bce(lg, y, pos_weight)
    if name == "smoothed_bce":
        return lambda lg, y: smoothed_bce(lg, y, smoothing)
    if name == "pairwise_auc":
        return pairwise_auc_loss
    raise ValueError(f"unknown loss {name!r}; expected one of {LOSSES}")
