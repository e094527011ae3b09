import numpy as np
import pytest
from sklearn.metrics import accuracy_score, f1_score, roc_auc_score

from jpg import metrics


@pytest.mark.parametrize("seed", range(5))
def test_equal_to_scikit_learn_on_random_inputs(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 3000))
    y = rng.integers(0, 2, n)
    p = rng.random(n).astype(np.float32)
    if seed % 2:  # ties: coarse scores
        p = np.round(p * 10) / 10
    assert float(metrics.accuracy(y, p)) == pytest.approx(accuracy_score(y, p >= 0.5), abs=1e-6)
    assert float(metrics.f1(y, p)) == pytest.approx(f1_score(y, p >= 0.5), abs=1e-6)
    assert float(metrics.auc_roc(y, p)) == pytest.approx(roc_auc_score(y, p), abs=1e-5)


def test_auc_extremes_and_one_class():
    y = np.array([0, 0, 1, 1])
    assert float(metrics.auc_roc(y, np.array([0.1, 0.2, 0.8, 0.9]))) == 1.0
    assert float(metrics.auc_roc(y, np.array([0.9, 0.8, 0.2, 0.1]))) == 0.0
    assert float(metrics.auc_roc(y, np.full(4, 0.5))) == 0.5
    assert np.isnan(float(metrics.auc_roc(np.ones(4), np.linspace(0, 1, 4))))
    # a NaN score has no rank: sorted last, it counted as beating every failure (AUC 1.11 once)
    assert np.isnan(float(metrics.auc_roc(y, np.array([0.1, 0.2, np.nan, 0.9]))))


def test_f1_without_positives_is_zero():
    assert float(metrics.f1(np.zeros(5), np.zeros(5))) == 0.0


def test_calibration():
    rng = np.random.default_rng(0)
    p = rng.random(200_000)
    y = rng.random(200_000) < p  # perfectly calibrated
    assert float(metrics.expected_calibration_error(y, p)) < 0.01
    assert float(metrics.expected_calibration_error(y, p**3)) > 0.1  # overconfident in failure
    mean_p, rate, count = metrics.reliability(y, p, bins=10)
    assert float(count.sum()) == 200_000
    np.testing.assert_allclose(np.asarray(rate), np.asarray(mean_p), atol=0.01)


@pytest.mark.parametrize("ties", [False, True])
def test_auc_with_many_positives_does_not_overflow(ties):
    # 100,000 positives: n_pos * (n_pos + 1) and n_pos * n_neg overflow int32 (past ~46k positives).
    rng = np.random.default_rng(7)
    y = np.concatenate([np.ones(100_000, np.int32), np.zeros(50_000, np.int32)])
    p = np.concatenate([rng.normal(0.6, 0.15, 100_000), rng.normal(0.4, 0.15, 50_000)]).clip(0, 1)
    p = p.astype(np.float32)
    if ties:  # coarse scores: every value shared by many of both classes
        p = np.round(p * 20) / 20
    expected = roc_auc_score(y, p)
    assert 0.7 < expected < 0.9
    assert float(metrics.auc_roc(y, p)) == pytest.approx(expected, abs=1e-5)
    assert float(metrics.summary(y, p)["auc"]) == pytest.approx(expected, abs=1e-5)
