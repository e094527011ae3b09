"""Calibrating the GSP's P on held-out data: temperature scaling, isotonic regression, or none.

The gsp stage fits the map on the validation split (never the test split) and stores it
with the GSP's checkpoint (``{"method", ...}`` in its metadata); the predictor applies it
to every P it returns, so the gate (P >= tau), the SAC reward and the evaluation all see
the calibrated value. ECE before and after is reported on the test split.

* ``temperature``: ``P = sigmoid(logit / T)``, ``T`` minimising the validation
  negative log-likelihood (a 1-D search over ``log T``). It keeps the ranking (AUC).
* ``isotonic``: the monotone step function of P that best fits the validation labels
  (pool-adjacent-violators), applied by linear interpolation between its steps' centres.
* ``none``: P as the network gives it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jpg.configs import CALIBRATIONS

METHODS = CALIBRATIONS  # the names live with the config layer (jpg.configs)


def _nll(logits: np.ndarray, y: np.ndarray, t: float) -> float:
    z = logits / t
    # log(1 + e^z) - y z, stably
    return float(np.mean(np.logaddexp(0.0, z) - y * z))


def fit_temperature(logits, labels) -> float:
    """The temperature minimising the NLL of ``sigmoid(logits / T)`` (golden-section on log T)."""
    logits, y = np.asarray(logits, np.float64), np.asarray(labels, np.float64)
    lo, hi = np.log(0.05), np.log(20.0)
    g = (np.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = _nll(logits, y, np.exp(a)), _nll(logits, y, np.exp(b))
    for _ in range(80):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = _nll(logits, y, np.exp(a))
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = _nll(logits, y, np.exp(b))
    return float(np.exp((lo + hi) / 2))


def fit_isotonic(probs, labels) -> tuple[list[float], list[float]]:
    """Pool-adjacent-violators: ``(x, y)`` knots of the monotone fit of labels on probs
    (x: each pooled block's mean P, y: its mean label)."""
    order = np.argsort(np.asarray(probs, np.float64), kind="stable")
    p = np.asarray(probs, np.float64)[order]
    y = np.asarray(labels, np.float64)[order]
    blocks: list[list[float]] = []  # [sum_y, sum_p, count]
    for pi, yi in zip(p, y):
        blocks.append([yi, pi, 1.0])
        while len(blocks) > 1 and blocks[-2][0] / blocks[-2][2] >= blocks[-1][0] / blocks[-1][2]:
            sy, sp, n = blocks.pop()
            blocks[-1][0] += sy
            blocks[-1][1] += sp
            blocks[-1][2] += n
    xs = [b[1] / b[2] for b in blocks]
    ys = [b[0] / b[2] for b in blocks]
    return xs, ys


def fit(method: str, logits, labels) -> dict:
    """The calibration map of ``method`` fitted on (logits, labels): JSON, for the checkpoint."""
    if method not in METHODS:
        raise ValueError(f"calibration must be one of {METHODS}, got {method!r}")
    if method == "temperature":
        return {"method": method, "temperature": fit_temperature(logits, labels)}
    if method == "isotonic":
        x, y = fit_isotonic(jax.nn.sigmoid(jnp.asarray(logits)), labels)
        return {"method": method, "x": x, "y": y}
    return {"method": "none"}


def apply(cal: dict | None, logits: jax.Array) -> jax.Array:
    """Calibrated P from logits (traceable; ``cal`` is a :func:`fit` result, None: none)."""
    method = "none" if cal is None else cal["method"]
    if method == "temperature":
        return jax.nn.sigmoid(logits / cal["temperature"])
    p = jax.nn.sigmoid(logits)
    if method == "isotonic":
        return jnp.interp(p, jnp.asarray(cal["x"], jnp.float32), jnp.asarray(cal["y"], jnp.float32))
    return p
