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


def test_sign_flip_p_and_the_two_level_interval():
    rng = np.random.default_rng(1)
    assert stats.sign_flip_p(np.zeros(50)) == 1.0
    # a clear lead: 30 scenes won, 2 lost; about the exact binomial's 2 * P(X <= 2 | 32, 1/2) = 2.5e-7
    d = np.array([1.0] * 30 + [-1.0] * 2 + [0.0] * 68)
    assert stats.sign_flip_p(d, n_perm=20_000) == pytest.approx(1 / 20_001)
    tie = np.array([1.0] * 10 + [-1.0] * 10 + [0.0] * 80)
    assert stats.sign_flip_p(tie) > 0.9
    assert stats.sign_flip_p(d) == stats.sign_flip_p(d)  # seeded

    def eps(success):
        return [{"seed": i, "grasp_success": bool(s)} for i, s in enumerate(success)]

    base = rng.random(200) < 0.7
    better = base | (rng.random(200) < 0.3)
    one = stats.paired_scenes([eps(better)], [eps(base)])
    assert one["diff"] == pytest.approx(better.mean() - base.mean()) and one["n_seeds"] == 1
    assert one["ci_scenes"][0] < one["diff"] < one["ci_scenes"][1] and one["p_scenes"] < 0.01
    # three seeds that disagree: the interval widens with the seeds' spread, the mean stays
    worse = base & (rng.random(200) < 0.8)
    three = stats.paired_scenes([eps(better), eps(base), eps(worse)], [eps(base)] * 3)
    assert three["diff"] == pytest.approx(np.mean([better.mean(), base.mean(), worse.mean()]) - base.mean())
    assert three["ci_scenes"][1] - three["ci_scenes"][0] > one["ci_scenes"][1] - one["ci_scenes"][0]
    with pytest.raises(ValueError, match="same scenes"):
        stats.paired_scenes([eps(better)], [eps(base)[::-1]])


def test_seeds_scenes_interval_holds_the_scenes_variance():
    rng = np.random.default_rng(3)
    succ = rng.random(300) < 0.8

    def run(success, pushes=1):
        return [
            {"grasp_success": bool(s), "grasped": True, "pushes": pushes, "p": [0.2, 0.6][: pushes + 1]}
            for s in success
        ]

    # three seeds with the same episodes: the t-interval across them has no width, but the
    # scenes still vary, and the two-level interval is about the scenes' Wilson interval
    same = [run(succ)] * 3
    across = stats.across_seeds([succ.mean()] * 3)["ci"]
    ci = stats.seeds_scenes_ci(same)
    assert across[0] == pytest.approx(across[1])
    lo, hi = ci["tcr"]
    wlo, whi = stats.wilson(int(succ.sum()), len(succ))
    assert lo < succ.mean() < hi and hi - lo == pytest.approx(whi - wlo, rel=0.25)
    assert ci["apc"] == (1.0, 1.0) and ci["psr"] == (1.0, 1.0)  # every episode: one push, P rose
    # seeds that disagree widen it
    other = rng.random(300) < 0.6
    wide = stats.seeds_scenes_ci([run(succ), run(other), run(succ)])
    assert wide["tcr"][1] - wide["tcr"][0] > hi - lo
    # GSR is successes over grasps: episodes without a grasp do not count against it
    half = [{**e, "grasped": bool(k % 2), "grasp_success": bool(k % 2)} for k, e in enumerate(run(succ))]
    g = stats.seeds_scenes_ci([half] * 2)
    assert g["gsr"] == (1.0, 1.0) and g["tcr"][0] < 0.5 < g["tcr"][1]
    with pytest.raises(ValueError, match="same scenes"):
        stats.seeds_scenes_ci([run(succ), run(succ[:10])])


def test_psr_interval_resamples_episodes_not_pushes():
    # 20 episodes of 5 pushes each: all rise in half the episodes, none in the others. Pushes as
    # independent trials (Wilson over 100) would give about [0.40, 0.60]; episodes give a wider one
    eps = [{"p": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6] if k % 2 else [0.6] * 6, "pushes": 5} for k in range(20)]
    lo, hi = stats.psr_interval(eps)
    wlo, whi = stats.wilson(50, 100)
    assert lo < 0.5 < hi and hi - lo > 1.5 * (whi - wlo)
    assert all(math.isnan(v) for v in stats.psr_interval([{"p": [0.5], "pushes": 0}]))


def test_at_grasp_compares_p_before_the_grasp_with_the_outcome():
    eps = [
        {"p": [0.2, 0.95], "grasped": True, "grasp_success": True},
        {"p": [0.3, 0.92], "grasped": True, "grasp_success": False},
        {"p": [0.1, 0.15], "grasped": True, "grasp_success": False},
        {"p": [0.4, 0.0], "grasped": False, "grasp_success": False},  # pushed out: no grasp, not counted
    ]
    a = stats.at_grasp(eps)
    assert a["grasps"] == 3 and a["mean_p"] == pytest.approx((0.95 + 0.92 + 0.15) / 3)
    assert a["success_rate"] == pytest.approx(1 / 3)
    # bins: [0.1, 0.2) holds 0.15 (success 0), [0.9, 1.0] holds 0.95 and 0.92 (success 1/2)
    assert [b[:3] for b in a["bins"]] == [[pytest.approx(0.1), pytest.approx(0.2), 1], [pytest.approx(0.9), 1.0, 2]]
    assert a["ece"] == pytest.approx((1 / 3) * 0.15 + (2 / 3) * abs(0.935 - 0.5))


def _pushes_ep(p, tau=0.8, success=False):
    return {"p": p, "tau": tau, "pushes": len(p) - 1, "grasp_success": success}


def test_psr_by_p_bins_each_push_by_the_p_it_starts_from():
    from jpg.eval.stats import psr_by_p

    eps = [_pushes_ep([0.15, 0.35, 0.75, 0.85]), _pushes_ep([0.72, 0.70]), _pushes_ep([0.9])]  # the last does not push
    out = psr_by_p(eps)
    assert out["pushes"] == 4 and out["psr"] == 0.75
    by = {(round(b[0], 1)): b for b in out["bins"]}
    assert by[0.1][2:5] == [1, 1, 1.0] and by[0.3][2:5] == [1, 1, 1.0]
    assert by[0.7][2:4] == [2, 1] and by[0.7][4] == 0.5 and abs(by[0.7][5] - (0.10 - 0.02) / 2) < 1e-9
    assert by[0.5][2] == 0 and by[0.5][4] is None  # no push starts there
    assert out["pushing_episodes"] == 2 and out["reach_tau"] == 0.5  # the first reached 0.8, the second did not


def test_matched_apc_gap_reads_the_other_frontier_at_ours_apc():
    from jpg.eval.stats import matched_apc_gap

    rng = np.random.default_rng(0)
    n = 400

    # the other method: TCR 0.6 at APC 1, 0.8 at APC 3 (linear between); ours: 0.8 at APC 2
    def method(points, runs):
        s = np.stack([np.stack([rng.random(n) < t for _ in range(runs)]) for _, t in points]).astype(float)
        p = np.stack([np.full((runs, n), a) for a, _ in points])
        return {"taus": [0.5, 0.9][: len(points)], "success": s, "pushes": p}

    ours = method([(1.0, 0.5), (2.0, 0.8)], 3)
    other = method([(1.0, 0.6), (3.0, 0.8)], 1)
    g = matched_apc_gap(ours, other, 0.9, n_boot=300)
    expect = ours["success"][1].mean() - (other["success"][0].mean() + other["success"][1].mean()) / 2
    assert abs(g["diff"] - expect) < 1e-9 and g["apc"] == 2.0 and g["defined"] == 1.0
    assert g["ci"][0] < g["diff"] < g["ci"][1] and g["ci"][1] - g["ci"][0] < 0.15
    # ours' APC beyond the other's range: no gap (not extrapolated)
    far = method([(1.0, 0.5), (4.0, 0.9)], 3)
    assert matched_apc_gap(far, other, 0.9, n_boot=50)["diff"] is None
    with pytest.raises(ValueError, match="share their scenes"):
        cut = {**other, "success": other["success"][..., :10], "pushes": other["pushes"][..., :10]}
        matched_apc_gap(ours, cut, 0.9)


def test_retry_metrics_count_every_grasp_and_the_actions_of_completed_tasks():
    from jpg.eval.stats import retry_metrics

    eps = [
        {"grasps": [True], "actions": 1, "pushes": 0, "grasp_success": True, "out_of_workspace": False},
        {"grasps": [False, False, True], "actions": 5, "pushes": 2, "grasp_success": True, "out_of_workspace": False},
        {"grasps": [False], "actions": 3, "pushes": 2, "grasp_success": False, "out_of_workspace": True},
    ]
    m = retry_metrics(eps)
    assert m["completion"] == 2 / 3 and m["grasps"] == 5 and m["grasp_success"] == 2 / 5
    assert m["actions_per_completion"] == 3.0 and m["out_of_workspace"] == 1
    assert m["completion_ci"][0] < 2 / 3 < m["completion_ci"][1]
