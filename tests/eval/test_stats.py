"""jpg.eval.stats: rates, intervals, the exact McNemar test, paired differences, outcomes."""

import math

import numpy as np
import pytest

from jpg.eval import stats


def test_wilson_interval_known_values():
    lo, hi = stats.wilson(88, 100)
    assert lo == pytest.approx(0.8019, abs=1e-3) and hi == pytest.approx(0.9300, abs=1e-3)
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(10, 10)[1] == 1.0
    assert all(math.isnan(v) for v in stats.wilson(0, 0))


def test_bootstrap_interval_covers_the_mean_and_is_seeded():
    x = np.random.default_rng(0).integers(0, 6, 100)
    lo, hi = stats.bootstrap_mean(x)
    assert lo < x.mean() < hi and hi - lo < 1.0
    assert stats.bootstrap_mean(x) == (lo, hi)
    assert stats.bootstrap_mean([2, 2, 2]) == (2.0, 2.0)


def _ep(pushes, p, grasped, success, tau=0.5):
    return {"tau": tau, "pushes": pushes, "p": p, "grasped": grasped, "grasp_success": success}


def test_metrics_definitions():
    eps = [
        _ep(0, [0.9], True, True),
        _ep(2, [0.2, 0.4, 0.3], True, False),  # one rise in two pushes
        _ep(1, [0.1, 0.0], False, False),  # pushed out of the workspace: no grasp
        _ep(3, [0.1, 0.2, 0.3, 0.6], True, True),  # three rises
    ]
    for e in eps:
        e["out_of_workspace"] = not e["grasped"]
    m = stats.metrics(eps, gated=True)
    assert m["gsr"] == pytest.approx(2 / 3)  # successes over grasp attempts
    assert m["tcr"] == pytest.approx(2 / 4)  # successes over episodes
    assert m["apc"] == pytest.approx(6 / 4)
    assert m["psr"] == pytest.approx(4 / 6)
    assert m["grasps"] == 3 and m["pushes"] == 6 and m["out_of_workspace"] == 1
    # P reached tau (0.5) in the first and last; the second grasped after its pushes at P 0.3
    assert (m["stopped"], m["stopped_success"], m["pushes_used_up"], m["pushes_used_up_success"]) == (2, 2, 1, 0)
    assert m["mean_dp"] == pytest.approx((0.2 - 0.1 - 0.1 + 0.1 + 0.1 + 0.3) / 6)  # over the six pushes
    assert math.isnan(m["push_height"])  # these records name no points
    eps[1]["points"] = [[0.0, 0.0, -1.0], [0.5, 0.5, 0.5]]
    assert stats.metrics(eps)["push_height"] == pytest.approx(-0.25)


def test_outcomes_tell_the_gate_from_the_pushes():
    """A gated method's episode that ends at P >= tau stopped there; an ungated one's (the
    heuristic pushes 5 times whatever P says) used its pushes up, even at a high P."""
    gated = [
        _ep(1, [0.3, 0.8], True, False, 0.7),  # stopped at tau, the grasp missed
        _ep(5, [0.3, 0.4, 0.5, 0.4, 0.5, 0.6], True, True, 0.7),  # never reached tau
        _ep(2, [0.3, 0.5, 0.0], False, False, 0.7),
    ]
    ungated = [_ep(5, [0.3, 0.9, 0.9, 0.9, 0.9, 0.9], True, True, 0.7)]
    for e in gated + ungated:
        e["out_of_workspace"] = not e["grasped"]
    assert stats.outcomes(gated, gated=True) == {
        "stopped": 1,
        "stopped_success": 0,
        "pushes_used_up": 1,
        "pushes_used_up_success": 1,
        "out_of_workspace": 1,
    }
    assert stats.outcomes(ungated, gated=False)["pushes_used_up_success"] == 1
    assert stats.outcomes(ungated, gated=True)["stopped_success"] == 1  # the same episode, read as gated


def test_mcnemar_and_paired_differences():
    # exact McNemar: 10 discordant pairs, all one way: p = 2 / 2^10
    assert stats.mcnemar_exact(10, 0) == pytest.approx(2 / 1024)
    assert stats.mcnemar_exact(3, 3) == 1.0 and stats.mcnemar_exact(0, 0) == 1.0
    ours = [{"seed": i, "grasp_success": i < 8} for i in range(10)]
    other = [{"seed": i, "grasp_success": i < 5 or i == 9} for i in range(10)]
    q = stats.paired_tcr(ours, other)
    assert q["diff"] == pytest.approx(0.2) and q["n"] == 10 and (q["ours_only"], q["other_only"]) == (3, 1)
    assert q["mcnemar_p"] == pytest.approx(2 * (1 + 4) / 16)
    assert q["ci"][0] <= 0.2 <= q["ci"][1]
    with pytest.raises(ValueError, match="same scenes"):
        stats.paired_tcr(ours, other[::-1])


def test_across_seeds_and_mean_table():
    a = stats.across_seeds([0.8, 0.9, 0.85])
    assert a["mean"] == pytest.approx(0.85) and a["n"] == 3
    half = 4.303 * np.std([0.8, 0.9, 0.85], ddof=1) / math.sqrt(3)
    assert a["ci"] == pytest.approx((0.85 - half, 0.85 + half))
    assert all(math.isnan(v) for v in stats.across_seeds([0.8])["ci"])
    eps = [{**_ep(1, [0.2, 0.6], True, k % 2 == 0), "out_of_workspace": False} for k in range(4)]
    t = stats.mean_table([stats.metrics(eps[:2], True), stats.metrics(eps[2:], True)])
    assert t["tcr"] == 0.5 and t["episodes"] == 4 and t["ci"]["tcr"] == t["across"]["tcr"]["ci"]
