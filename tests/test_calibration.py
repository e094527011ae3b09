"""Calibration: each method fits what it claims, on synthetic scores whose truth is known."""

import numpy as np
import pytest

from jpg import calibration, metrics


def _overconfident(n=20_000, t_true=2.5, seed=0):
    """Labels drawn from sigmoid(s), scores reported as t_true * s (too sure of themselves)."""
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 1.5, n)
    y = (rng.random(n) < 1 / (1 + np.exp(-s))).astype(np.float32)
    return (t_true * s).astype(np.float32), y


def test_temperature_recovers_the_true_temperature_and_lowers_ece():
    logits, y = _overconfident()
    cal = calibration.fit("temperature", logits, y)
    assert cal["temperature"] == pytest.approx(2.5, rel=0.05)
    before = calibration.apply(None, logits)
    after = calibration.apply(cal, logits)
    assert (
        float(metrics.expected_calibration_error(y, after))
        < 0.02
        < float(metrics.expected_calibration_error(y, before))
    )
    # a temperature keeps the ranking: the AUC does not move
    assert float(metrics.auc_roc(y, after)) == pytest.approx(float(metrics.auc_roc(y, before)), abs=1e-6)


def test_isotonic_is_monotone_and_matches_the_pooled_rates():
    p = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    y = np.array([0, 1, 0, 0, 1, 1])  # 0.2's success and 0.3-0.4's failures violate the order: pooled
    x, v = calibration.fit_isotonic(p, y)
    assert v == sorted(v)  # monotone
    np.testing.assert_allclose(v, [0.0, 1 / 3, 1.0])  # {0.1}, {0.2, 0.3, 0.4}, {0.5, 0.6}
    np.testing.assert_allclose(x, [0.1, 0.3, 0.55])
    logits, labels = _overconfident(seed=1)
    cal = calibration.fit("isotonic", logits, labels)
    after = np.asarray(calibration.apply(cal, logits))
    assert np.all(np.diff(after[np.argsort(logits)]) >= -1e-7)  # still monotone in the score
    assert float(metrics.expected_calibration_error(labels, after)) < 0.02


def test_none_and_unknown():
    logits, y = _overconfident(n=100)
    np.testing.assert_allclose(
        calibration.apply(calibration.fit("none", logits, y), logits), 1 / (1 + np.exp(-logits)), rtol=1e-6
    )
    with pytest.raises(ValueError, match="calibration must be one of"):
        calibration.fit("platt", logits, y)
