"""jpg.eval.protocol: the tau rules and the smoke run's Table I, recomputed from its episodes."""

import json

import numpy as np
import pytest

from jpg.eval import protocol


def test_tau_rules():
    sweep = [
        {"tau": 0.3, "tcr": 0.7, "apc": 0.5},
        {"tau": 0.6, "tcr": 0.8, "apc": 1.5},
        {"tau": 0.8, "tcr": 0.8, "apc": 1.2},
    ]
    assert protocol.choose_tau(sweep, "max_tcr", 0.5) == 0.8  # the tie at 0.8 goes to fewer pushes
    assert protocol.choose_tau(sweep, "fixed", 0.5) == 0.5
    # max_tcr_1se: the fewest pushes within one binomial standard error of the highest TCR
    flat = [
        {"tau": 0.7, "tcr": 0.854, "apc": 1.47, "episodes": 900},
        {"tau": 0.8, "tcr": 0.861, "apc": 1.83, "episodes": 900},
        {"tau": 0.9, "tcr": 0.859, "apc": 2.37, "episodes": 900},
        {"tau": 0.6, "tcr": 0.821, "apc": 1.25, "episodes": 900},
    ]
    assert protocol.choose_tau(flat, "max_tcr", 0.5) == 0.8
    assert protocol.choose_tau(flat, "max_tcr_1se", 0.5) == 0.7  # se 0.0116: 0.854 is within, 0.821 is not
    # at a TCR of 1 the error stays positive: one episode in 100 below is within, three are not
    top = {"tau": 0.9, "tcr": 1.0, "apc": 2.0, "episodes": 100}
    assert protocol.choose_tau([top, {"tau": 0.7, "tcr": 0.99, "apc": 1.0, "episodes": 100}], "max_tcr_1se", 0.5) == 0.7
    assert protocol.choose_tau([top, {"tau": 0.7, "tcr": 0.97, "apc": 1.0, "episodes": 100}], "max_tcr_1se", 0.5) == 0.9
    tight = [dict(q, episodes=90_000) for q in flat]  # se 0.0012: only the highest is within
    assert protocol.choose_tau(tight, "max_tcr_1se", 0.5) == 0.8
    with pytest.raises(ValueError, match="needs each sweep point's 'episodes'"):
        protocol.choose_tau(sweep, "max_tcr_1se", 0.5)
    with pytest.raises(ValueError, match="expected one of fixed, max_tcr, max_tcr_1se, max_tcr_1se_scenes"):
        protocol.choose_tau(sweep, "best", 0.5)


def test_the_scenes_rule_gives_every_method_the_same_window_whatever_its_seeds():
    """max_tcr_1se pools a trained method's seeds (900 episodes of 300 scenes) and so gives it
    a window sqrt(3) narrower than a method without seeds (300); max_tcr_1se_scenes takes the
    error over the 300 scenes for both, so the same sweep gets the same tau."""
    sweep = [
        {"tau": 0.7, "tcr": 0.826, "apc": 1.5},
        {"tau": 0.8, "tcr": 0.840, "apc": 1.9},
        {"tau": 0.9, "tcr": 0.845, "apc": 2.4},
    ]  # se over 300 scenes 0.021; over 900 episodes 0.012: 0.826 is within the first only
    trained = [dict(q, episodes=900, scenes=300) for q in sweep]
    untrained = [dict(q, episodes=300, scenes=300) for q in sweep]
    assert protocol.choose_tau(trained, "max_tcr_1se", 0.5) == 0.8
    assert protocol.choose_tau(untrained, "max_tcr_1se", 0.5) == 0.7
    assert protocol.choose_tau(trained, "max_tcr_1se_scenes", 0.5) == 0.7
    assert protocol.choose_tau(untrained, "max_tcr_1se_scenes", 0.5) == 0.7
    with pytest.raises(ValueError, match="needs each sweep point's 'scenes'"):
        protocol.choose_tau(sweep, "max_tcr_1se_scenes", 0.5)


def test_smoke_results_table(smoke_workdir):
    from jpg.recipe import load_recipe

    recipe = load_recipe("train/smoke.toml")
    res = json.loads((smoke_workdir / "eval" / "results.json").read_text())
    assert res["seeds"] == recipe.test_seeds()
    assert res["seed_blocks"] == {
        "train": [1000000, 2999999],
        "validation": [4000000, 4999999],
        "test": [3000100, 3999999],
    }
    assert set(res["methods"]) == set(recipe.eval.methods)
    for m in res["methods"].values():
        assert {"gsr", "tcr", "apc", "psr", "episodes", "ci"} <= set(m)
        assert m["episodes"] == recipe.eval.num_scenes
        assert set(m["ci"]) == {"gsr", "tcr", "apc", "psr"}
    assert res["methods"]["direct"]["apc"] == 0.0
    # standard JSON (a strict reader such as jq takes it): direct never pushes, so it has no PSR
    # and writes null, not Python's NaN
    text = (smoke_workdir / "eval" / "results.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"results.json holds {c}, which JSON has not"))
    assert res["methods"]["direct"]["psr"] is None and res["methods"]["direct"]["ci"]["psr"] == [None, None]
    assert res["methods"]["heuristic"]["apc"] <= recipe.eval.max_pushes
    # tau: chosen on the validation scenes by the rule, from the sweep recorded beside it
    t = res["tau"]
    assert t["rule"] == "max_tcr" and t["validation_scenes"] == recipe.eval.validation_scenes
    assert [q["tau"] for q in t["sweep"]] == sorted({*recipe.eval.sweep_taus, recipe.eval.tau_threshold})
    assert t["value"] == protocol.choose_tau(t["sweep"], "max_tcr", recipe.eval.tau_threshold)
    every = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    # the one-grasp episodes on the scenes of the seed blocks (not the hand-built cases, not the retry protocol's)
    eps = [e for e in every if "case" not in e and "retry_actions" not in e]
    val = set(recipe.validation_seeds())
    own = {m: v["value"] for m, v in res["tau_per_method"].items()}
    gated = [m for m in recipe.eval.methods if m in ("ours", "heuristic_gsp", "random_gsp", "sac_no_gsp_gated")]
    assert set(own) == set(gated) and own["ours"] == t["value"]
    for m in gated:  # each gated method's tau: the same rule on its own validation sweep
        assert [q["tau"] for q in res["frontier"][m]] == [q["tau"] for q in t["sweep"]]
        assert own[m] == protocol.choose_tau(res["frontier"][m], "max_tcr", recipe.eval.tau_threshold)
        assert all(q["n"] == recipe.eval.validation_scenes for q in res["frontier"][m])
    assert res["frontier"]["ours"] == [
        {"tau": q["tau"], "tcr": q["tcr"], "apc": q["apc"], "n": q["episodes"]} for q in t["sweep"]
    ]
    # on the test scenes, a method plays at its own tau, or (a gated one) at ours' too: all else is validation
    assert {e["seed"] for e in eps if e["tau"] not in (own.get(e["method"], t["value"]), t["value"])} <= val
    assert not val & set(res["seeds"])
    # every method saw the same scenes: the first P of each seed is the same for all of them
    first = {}
    for e in eps:
        first.setdefault(e["seed"], set()).add(round(e["p"][0], 5))
    assert all(len(v) == 1 for v in first.values())
    # the gated methods stop pushing once P >= tau
    for e in eps:
        if e["method"] in ("ours", "heuristic_gsp", "random_gsp", "sac_no_gsp_gated"):
            assert all(p < e["tau"] for p in e["p"][:-1])
            assert e["pushes"] == len(e["p"]) - 1
    cal = res["calibration"]  # fitted on the validation split, judged on the test split
    assert cal["method"] == recipe.gsp.calibration == "temperature"
    assert 0 <= cal["ece_before"] <= 1 and 0 <= cal["ece_after"] <= 1
    gsp_metrics = json.loads((smoke_workdir / "gsp" / "metrics.json").read_text())
    assert (
        gsp_metrics["calibration"]["temperature"] > 0 and (smoke_workdir / "figures" / "gsp_reliability.png").exists()
    )
    assert set(res["paired"]) == set(recipe.eval.methods) - {"ours"}
    for q in res["paired"].values():
        assert q["n"] == recipe.eval.num_scenes and 0 <= q["mcnemar_p"] <= 1
        lo, hi = q["ci_scenes"]  # resampling scenes (one training seed: the scenes alone)
        assert lo <= q["diff"] <= hi and 0 < q["p_scenes"] <= 1
    # the checkpoints the table used, and the code: what the test ledger records
    from jpg import ckpt

    models = res["models"]
    assert models["ae"] == ckpt.metadata(smoke_workdir / "ckpt" / "ae")["sha256"]
    assert models["gsp"] == ckpt.metadata(smoke_workdir / "ckpt" / "gsp")["sha256"]
    assert set(models["policies"]) == {"ours", "sac_no_gsp"} and res["commit"]
    assert models["policies"]["ours"] == ckpt.metadata(smoke_workdir / "ckpt" / "policy" / "ours")["sha256"]
    # sac_no_gsp_gated: the SAC without the GSP, stopping as ours does
    stops = [
        e
        for e in eps
        if e["method"] == "sac_no_gsp_gated" and e["tau"] == own["sac_no_gsp_gated"] and e["seed"] in res["seeds"]
    ]
    free = {e["seed"]: e for e in eps if e["method"] == "sac_no_gsp" and e["seed"] in res["seeds"]}
    assert len(stops) == recipe.eval.num_scenes
    for e in stops:  # the same policy: its pushes are the ungated one's until it stops
        assert e["points"] == free[e["seed"]]["points"][: e["pushes"]]
    # at the grasp: over the grasps, the mean P before each and the outcome
    for m, a in res["at_grasp"].items():
        tau_m = own.get(m, t["value"])
        mine = [e for e in eps if e["method"] == m and e["tau"] == tau_m and e["seed"] in res["seeds"]]
        grasped = [e for e in mine if e["grasped"]]
        assert a["grasps"] == len(grasped) and sum(b[2] for b in a["bins"]) == len(grasped)
        if grasped:
            assert a["mean_p"] == pytest.approx(sum(e["p"][-1] for e in grasped) / len(grasped))
    # where the methods can differ: the scenes whose first P is below tau
    st = res["strata"]
    first_p = {e["seed"]: e["p"][0] for e in eps if e["seed"] in res["seeds"]}
    assert st["below_tau"]["scenes"] == sum(p < t["value"] for p in first_p.values())
    assert st["below_tau"]["scenes"] + st["at_or_above_tau"]["scenes"] == recipe.eval.num_scenes
    vt = st["visible_terciles"]  # by the target's visible share at the start, the same for every method
    visible = sorted({e["seed"]: e["visible"] for e in eps if e["seed"] in res["seeds"]}.values())
    part = [v for v in visible if v < 1.0]  # the terciles split the partly hidden targets
    assert vt["whole"]["scenes"] == len(visible) - len(part)
    if part:
        assert part[0] <= vt["edges"][0] <= vt["edges"][1] <= part[-1]
        assert vt["low"]["scenes"] == sum(v <= vt["edges"][0] for v in part)
        assert vt["high"]["scenes"] == sum(v > vt["edges"][1] for v in part)
    assert sum(vt[k]["scenes"] for k in ("low", "mid", "high", "whole")) == recipe.eval.num_scenes
    assert all(0.0 < v <= 1.0 for v in visible)
    # the other gated methods at ours' tau too, paired with ours on the same scenes
    at = res["at_ours_tau"]
    assert at["tau"] == t["value"] and set(at["methods"]) == set(gated) - {"ours"}
    for m, v in at["methods"].items():
        mine = [e for e in eps if e["method"] == m and e["tau"] == t["value"] and e["seed"] in res["seeds"]]
        assert len(mine) == v["episodes"] == recipe.eval.num_scenes
        assert v["tcr"] == pytest.approx(sum(e["grasp_success"] for e in mine) / len(mine))
        assert at["paired"][m]["n"] == recipe.eval.num_scenes
    # other push budgets, on the validation scenes, each gated method at its own tau
    for b in recipe.eval.budgets:
        for m, v in res["budgets"][str(b)].items():
            mine = [e for e in eps if e["method"] == m and e["max_pushes"] == b and e["tau"] == own[m]]
            assert {e["seed"] for e in mine} == val and v["n"] == len(mine) and v["tau"] == own[m]
            assert v["tcr"] == pytest.approx(sum(e["grasp_success"] for e in mine) / len(mine))
            assert max(e["pushes"] for e in mine) <= b
    # the hand-built cases: every method on every variant of every case the recipe names, and no other
    assert list(res["cases"]) == list(recipe.eval.cases) and len(recipe.eval.cases) >= 2
    assert {e["case"] for e in every if e.get("case")} == set(recipe.eval.cases)
    for c, row in res["cases"].items():
        assert set(row) == set(recipe.eval.methods)
        for m, v in row.items():
            mine = [e for e in every if e.get("case") == c and e["method"] == m and "retry_actions" not in e]
            assert v["n"] == len(mine) == recipe.eval.case_variants
            assert v["tcr"] == pytest.approx(sum(e["grasp_success"] for e in mine) / len(mine))
    report = (smoke_workdir / "report.md").read_text()
    assert "paper: ours" in report and "| GSR |" in report and str(res["seeds"][0]) in report
    assert "McNemar" in report and "| heuristic_gsp |" in report
    # the look at the test scenes is in the test ledger (the session's, under pytest) and the run's own record
    assert res["ledger"].startswith(("a regression check, line", "a repeat of test ledger line")), res["ledger"]
    assert f"The test ledger recorded this look: {res['ledger']}" in report
    own = [json.loads(x) for x in (smoke_workdir / "eval" / "test_looks.jsonl").read_text().splitlines()]
    assert own[-1]["look"] == "regression check" and own[-1]["models"] == res["models"]
    assert own[-1]["episodes"] == res["episodes_digest"] and own[-1]["scenes"] == [res["seeds"][0], res["seeds"][-1]]
    assert len(res["episodes_digest"]) == 64
    assert "at ours' tau" in report and "| sandwiched |" in report and "| budget |" in report
    for m, v in next(iter(res["budgets"].values())).items():  # each column says its own episodes
        assert f" {m} ({v['n']}) |" in report
    for fig in ("frontier", "at_grasp"):
        assert (smoke_workdir / "figures" / f"{fig}.png").stat().st_size > 1000


def test_results_recomputed_from_the_episode_records(smoke_workdir):
    """Every figure of results.json follows from eval/episodes.jsonl, recomputed here by hand."""
    from jpg.recipe import load_recipe

    res = json.loads((smoke_workdir / "eval" / "results.json").read_text())
    eps = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    eps = [e for e in eps if "case" not in e and "retry_actions" not in e]
    for method, m in res["methods"].items():
        tau = res["tau_per_method"].get(method, res["tau"])["value"]  # a gated method at its own
        mine = [e for e in eps if e["method"] == method and e["tau"] == tau and e["seed"] in res["seeds"]]
        assert sorted(e["seed"] for e in mine) == res["seeds"]
        grasps = [e for e in mine if e["grasped"]]
        n_succ = sum(1 for e in mine if e["grasp_success"])
        pushes = [len(e["points"]) for e in mine]
        rises = sum(1 for e in mine for i in range(len(e["p"]) - 1) if e["p"][i + 1] > e["p"][i])
        assert m["episodes"] == len(mine) and m["grasps"] == len(grasps) and m["successes"] == n_succ
        assert m["tcr"] == pytest.approx(n_succ / len(mine))
        assert m["gsr"] == pytest.approx(n_succ / len(grasps)) if grasps else m["gsr"] is None  # undefined: null
        assert m["apc"] == pytest.approx(sum(pushes) / len(mine))
        assert m["psr"] == pytest.approx(rises / sum(pushes)) if sum(pushes) else m["psr"] is None
        assert m["out_of_workspace"] == sum(1 for e in mine if not e["grasped"])
        lo, hi = m["ci"]["tcr"]
        assert lo <= m["tcr"] <= hi
    val = set(load_recipe("train/smoke.toml").validation_seeds())
    budget = res["gated_max_pushes"]
    for method, sweep in res["frontier"].items():
        for point in sweep:
            mine = [
                e
                for e in eps
                if e["method"] == method and e["tau"] == point["tau"] and e["seed"] in val and e["max_pushes"] == budget
            ]
            assert len(mine) == res["tau"]["validation_scenes"] == point["n"]
            assert point["tcr"] == pytest.approx(sum(e["grasp_success"] for e in mine) / len(mine))
            assert point["apc"] == pytest.approx(sum(len(e["points"]) for e in mine) / len(mine))


def test_smoke_results_hold_the_yardstick(smoke_workdir):
    """The fixed rule's choice per method, each method at its own max-TCR tau, the matched-APC
    gap, PSR by the P a push starts from, the retry table and the per-case paired tests, each
    recomputed here from the smoke run's episodes."""
    from jpg.eval import stats
    from jpg.recipe import load_recipe

    recipe = load_recipe("train/smoke.toml")
    res = json.loads((smoke_workdir / "eval" / "results.json").read_text())
    every = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    gated = set(res["frontier"])
    assert set(res["tau_choices"]) == gated
    for m, choice in res["tau_choices"].items():
        assert set(choice) == {"max_tcr", "max_tcr_1se", "max_tcr_1se_scenes"}
        sweep = [dict(q, episodes=q["n"], scenes=recipe.eval.validation_scenes) for q in res["frontier"][m]]
        assert choice["max_tcr_1se_scenes"] == protocol.choose_tau(sweep, "max_tcr_1se_scenes", 0.5)
        assert res["at_max_tcr"]["taus"][m] == choice["max_tcr"]
    test = set(res["seeds"])
    for m, row in res["at_max_tcr"]["methods"].items():
        mine = [
            e
            for e in every
            if e["method"] == m and e["seed"] in test and e["tau"] == res["at_max_tcr"]["taus"][m]
            and "case" not in e and "retry_actions" not in e
        ]  # fmt: skip
        assert len(mine) == len(test) and row["tcr"] == pytest.approx(np.mean([e["grasp_success"] for e in mine]))
    assert set(res["frontier_gap"]) == gated - {"ours"}
    ours_point = next(q for q in res["frontier"]["ours"] if q["tau"] == res["tau"]["value"])
    for m, g in res["frontier_gap"].items():
        assert g["apc"] == pytest.approx(ours_point["apc"]) and g["tcr"] == pytest.approx(ours_point["tcr"])
        pts = sorted(res["frontier"][m], key=lambda q: q["apc"])
        apcs, tcrs = [q["apc"] for q in pts], [q["tcr"] for q in pts]
        if apcs[0] <= g["apc"] <= apcs[-1]:
            assert g["diff"] == pytest.approx(g["tcr"] - np.interp(g["apc"], apcs, tcrs))
        else:
            assert g["diff"] is None
    one_grasp = [e for e in every if e["seed"] in test and "case" not in e and "retry_actions" not in e]
    for m, v in res["psr_by_p"].items():
        tau = res["tau_per_method"].get(m, res["tau"])["value"]
        mine = [e for e in one_grasp if e["method"] == m and e["tau"] == tau]
        assert v == json.loads(json.dumps(stats.psr_by_p(mine)))
    retry = res["retry"]
    assert retry["actions"] == recipe.eval.retry_actions and set(retry["methods"]) == set(recipe.eval.methods)
    assert set(retry["cases"]) == set(recipe.eval.cases)
    for m, v in retry["methods"].items():
        mine = [e for e in every if e.get("retry_actions") == retry["actions"] and e["method"] == m and "case" not in e]
        assert v["episodes"] == len(mine) == len(test) and all(e["actions"] <= retry["actions"] for e in mine)
        assert v["completion"] == pytest.approx(np.mean([e["grasp_success"] for e in mine]))
        assert all(e["kinds"][-1] == "grasp" for e in mine if not e["out_of_workspace"])
    for row in res["cases"].values():
        for m, v in row.items():
            assert ("paired" in v) == (m != "ours") and v["ci"][0] <= v["tcr"] <= v["ci"][1]
            if m != "ours":
                assert v["paired"]["diff"] == pytest.approx(row["ours"]["tcr"] - v["tcr"])
    assert (smoke_workdir / "figures" / "frontier_gap.png").stat().st_size > 10_000


def test_the_cases_and_retry_tables_play_the_variants_from_case_first_variant(monkeypatch, tmp_path):
    from dataclasses import replace

    from jpg.eval import cases
    from jpg.recipe import load_recipe

    smoke = load_recipe("train/smoke.toml")
    every_case = {"cases": cases.CASES}  # all nine (the smoke recipe plays three)
    lean = replace(smoke.eval, methods=("heuristic", "direct"), case_variants=2, case_first_variant=7, **every_case)
    recipe = replace(smoke, eval=lean)
    asked = []

    def fake_run_jobs(workdir, recipe, jobs, progress=True, executor=None):
        asked.extend(jobs)
        record = {"grasp_success": True, "grasps": [True], "actions": 1, "pushes": 0, "out_of_workspace": False}
        return dict.fromkeys(jobs, record)

    monkeypatch.setattr(protocol, "run_jobs", fake_run_jobs)
    taus = dict.fromkeys(recipe.eval.methods, 0.5)
    table = protocol.cases_table(tmp_path, recipe, taus, progress=False)
    assert {(j.case, j.seed) for j in asked} == {(c, k) for c in cases.CASES for k in (7, 8)}
    assert table["lone"]["direct"]["n"] == 2
    asked.clear()
    retry = protocol.retry_table(tmp_path, recipe, taus, [3000100], progress=False)
    assert {(j.case, j.seed) for j in asked} == {(None, 3000100)} | {(c, k) for c in cases.CASES for k in (7, 8)}
    assert retry["cases"]["grid"]["heuristic"]["episodes"] == 2
    # the default keeps the variants every earlier table played: 0 onward
    assert list(smoke.eval.case_variant_ids()) == list(range(smoke.eval.case_variants))
