"""Evaluation: statistics, the height heuristic, and the smoke run's Table I."""

import json
import math
import shutil

import jax
import numpy as np
import pytest

from jpg import evaluate
from jpg import policy as policy_lib


def test_wilson_interval_known_values():
    lo, hi = evaluate.wilson(88, 100)
    assert lo == pytest.approx(0.8019, abs=1e-3) and hi == pytest.approx(0.9300, abs=1e-3)
    assert evaluate.wilson(0, 10)[0] == 0.0 and evaluate.wilson(10, 10)[1] == 1.0
    assert all(math.isnan(v) for v in evaluate.wilson(0, 0))


def test_bootstrap_interval_covers_the_mean_and_is_seeded():
    x = np.random.default_rng(0).integers(0, 6, 100)
    lo, hi = evaluate.bootstrap_mean(x)
    assert lo < x.mean() < hi and hi - lo < 1.0
    assert evaluate.bootstrap_mean(x) == (lo, hi)
    assert evaluate.bootstrap_mean([2, 2, 2]) == (2.0, 2.0)


def _ep(pushes, p, grasped, success, method="ours", tau=0.5):
    return {
        "method": method,
        "tau": tau,
        "pushes": pushes,
        "p": p,
        "grasped": grasped,
        "grasp_success": success,
        "out_of_workspace": not grasped,
    }


def test_metrics_definitions():
    eps = [
        _ep(0, [0.9], True, True),
        _ep(2, [0.2, 0.4, 0.3], True, False),  # one rise in two pushes
        _ep(1, [0.1, 0.0], False, False),  # pushed out of the workspace: no grasp
        _ep(3, [0.1, 0.2, 0.3, 0.6], True, True),  # three rises
    ]
    m = evaluate.metrics(eps)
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
    assert evaluate.metrics(eps)["push_height"] == pytest.approx(-0.25)


def test_outcomes_tell_the_gate_from_the_pushes():
    """A gated method's episode that ends at P >= tau stopped there; an ungated one's (the
    heuristic pushes 5 times whatever P says) used its pushes up, even at a high P."""
    eps = [
        _ep(1, [0.3, 0.8], True, False, "ours-seed1", 0.7),  # stopped at tau, the grasp missed
        _ep(5, [0.3, 0.4, 0.5, 0.4, 0.5, 0.6], True, True, "ours", 0.7),  # never reached tau
        _ep(5, [0.3, 0.9, 0.9, 0.9, 0.9, 0.9], True, True, "heuristic", 0.7),
        _ep(2, [0.3, 0.5, 0.0], False, False, "heuristic_gsp", 0.7),
    ]
    assert evaluate.outcomes(eps) == {
        "stopped": 1,
        "stopped_success": 0,
        "pushes_used_up": 2,
        "pushes_used_up_success": 2,
        "out_of_workspace": 1,
    }


def test_heuristic_pushes_the_tallest_neighbour(env):
    """A tall block 4 cm east of the target, a low one 4 cm west: push at the tall one."""
    scene = [
        {"half_extents": [0.015, 0.015, 0.01], "position": [0.0, 0.0, 0.01], "yaw": 0.0},
        {"half_extents": [0.012, 0.012, 0.03], "position": [0.04, 0.0, 0.03], "yaw": 0.0},
        {"half_extents": [0.012, 0.012, 0.01], "position": [-0.04, 0.0, 0.01], "yaw": 0.0},
    ]
    obs, info = env.reset(seed=0, options={"scene": scene, "target": 0})
    a = evaluate.heuristic_point(obs, info, env.cfg, below_top_m=0.01)
    box = np.asarray(env.cfg.push.box_m)
    offset = a * box / 2
    assert 0.025 <= offset[0] <= 0.05  # on the tall block (its faces span 2.8-5.2 cm)
    assert abs(offset[1]) <= 0.013
    # its top is 6 cm; the push goes 1 cm under it, clipped by the box's +2.5 cm over the target's centre
    assert offset[2] == pytest.approx(0.025, abs=1e-6)
    assert a.dtype == np.float32 and np.all(np.abs(a) <= 1)


def test_push_touches_reads_the_corridor_from_the_depth_image(env):
    """A block 4.5 cm east of the target: a push starting just short of it, towards the east,
    meets it (and the simulator moves that block). The same push without the block, one west
    over empty floor, and one whose fingertips pass over the block's top meet nothing (and
    move no block, the target included). The corridor starts 2 cm behind the contact point,
    clear of the target's own pixels in every case."""
    target = {"half_extents": [0.015, 0.015, 0.01], "position": [0.0, 0.0, 0.01], "yaw": 0.0}
    block = {"half_extents": [0.012, 0.012, 0.015], "position": [0.045, 0.0, 0.015], "yaw": 0.0}
    box = np.asarray(env.cfg.push.box_m)
    for scene, offset, touches in (
        ([target, block], [0.04, 0.0, -0.005], True),  # east, at 5 mm: into the block
        ([target], [0.04, 0.0, -0.005], False),  # the same push without the block
        ([target, block], [-0.04, 0.0, -0.005], False),  # west: empty floor
        ([target, block], [0.04, 0.0, 0.024], False),  # east, fingertips at 3.4 cm: over the 3 cm top
    ):
        obs, info = env.reset(seed=0, options={"scene": scene, "target": 0})
        a = (np.asarray(offset) / (box / 2)).astype(np.float32)
        assert evaluate.push_touches(obs, info, env.cfg, a) is touches, (len(scene), offset)
        w = env.world
        before = np.array([w.pose(b)[0] for b in w.blocks])
        env.step({"primitive": 0, "point": a})
        moved = np.abs(np.array([w.pose(b)[0] for b in w.blocks]) - before).max(axis=1)
        if touches:
            assert moved[1] > 0.005, moved  # the neighbour itself
        else:
            assert moved.max() < 0.005, (len(scene), offset, moved)


def test_ours_or_heuristic_pushes_where_the_critic_says(smoke_workdir, tmp_path, monkeypatch):
    """ours_or_heuristic pushes at the heuristic's point when the critic values it above the
    mean action, else (ties included) at the mean, and records each choice; the real policy
    scores the heuristic's point with the run's critic."""
    from jpg.config import from_dict
    from jpg.recipe import Recipe

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    runner = evaluate.Runner(work, recipe)
    seed = recipe.seeds.validation[0]
    obs, info = runner.env.reset(seed=seed)
    h = evaluate.heuristic_point(obs, info, runner.env.cfg, recipe.eval.heuristic_below_top_m)
    mean = np.array([0.1, -0.2, -0.9], np.float32)
    assert not np.allclose(h, mean)
    for q, want_h in (([0.0, 1.0], True), ([1.0, 0.0], False), ([0.5, 0.5], False)):
        seen, pushed = [], []

        def pol(z, p, mask, point, q=q, seen=seen):
            seen.append(np.array(point))
            return mean, np.array(q, np.float32)

        runner._policies["ours_or_heuristic"] = pol

        def step(action, step=runner.env.step, pushed=pushed):
            pushed.append(action["point"])
            return step(action)

        monkeypatch.setattr(runner.env, "step", step)
        rec = runner.episode("ours_or_heuristic", seed, tau=1.01, max_pushes=1)
        monkeypatch.undo()
        assert rec["heuristic"] == [want_h]
        np.testing.assert_array_equal(seen[0], h)  # the critic judged the heuristic's point of this scene
        np.testing.assert_array_equal(pushed[0], h if want_h else mean)
    # the real policy: the run's greedy action, and the critic's values of it and of the point
    del runner._policies["ours_or_heuristic"]
    evaluate.attach_critics(work, ["ours_or_heuristic"])
    z, p = runner.predictor.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
    got_mean, got_q = runner.policy("ours_or_heuristic")(z, p, obs["mask"], h)
    pol, actor = policy_lib.load(work / "ckpt" / "policy" / "ours")
    np.testing.assert_array_equal(got_mean, pol.greedy(actor)(z, p, obs["mask"]))  # ours' own push
    critic = policy_lib.load_critic(work / "ckpt" / "policy" / "ours")
    np.testing.assert_array_equal(got_q, pol.judge(actor, critic)(z, p, obs["mask"], h))
    assert got_q.shape == (2,) and np.all(np.isfinite(got_q))
    rec = runner.episode("ours_or_heuristic", seed, tau=1.01, max_pushes=2)
    assert len(rec["heuristic"]) == rec["pushes"] == 2
    two = [dict(rec, heuristic=[True, False]), dict(rec, heuristic=[True, True])]
    got = evaluate.outcomes(two)
    assert (got["heuristic_chosen"], got["pushes_judged"]) == (3, 4)  # compare prints these
    plain = {k: v for k, v in rec.items() if k != "heuristic"}  # another method's record
    assert "heuristic_chosen" not in evaluate.outcomes([plain])
    assert evaluate.method_settings("ours_or_heuristic", recipe) == {
        "heuristic_below_top_m": recipe.eval.heuristic_below_top_m
    }


def test_ours_contact_replaces_a_push_into_empty_floor(smoke_workdir, tmp_path, monkeypatch):
    """ours_contact pushes at the mean action when it meets something, else at the first
    sample that does (recorded in ``contact``), and at the mean when none does."""
    from jpg.config import from_dict
    from jpg.recipe import Recipe

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    runner = evaluate.Runner(work, recipe)
    seed = recipe.seeds.validation[0]
    cands = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [0.4, 0.4, 0.4]], np.float32)
    runner._policies["ours_contact"] = lambda z, p, mask, key: cands
    for meets, want in (({0.1, 0.3}, 0), ({0.3, 0.4}, 2), (set(), -1)):
        tried, pushed = [], []

        def touches(obs, info, cfg, c, meets=meets, tried=tried):
            tried.append(round(float(c[0]), 3))
            return round(float(c[0]), 3) in meets

        monkeypatch.setattr(evaluate, "push_touches", touches)

        def step(action, step=runner.env.step, pushed=pushed):
            pushed.append(action["point"])
            return step(action)

        monkeypatch.setattr(runner.env, "step", step)
        rec = runner.episode("ours_contact", seed, tau=1.01, max_pushes=1)
        assert rec["contact"] == [want]
        np.testing.assert_array_equal(pushed[0], cands[max(want, 0)])  # none met anything: the mean
        assert tried == [0.1, 0.2, 0.3, 0.4][: want + 1 if want >= 0 else 4]  # stops at the first that does
        monkeypatch.undo()
    # the real policy: the mean action first, then samples under the key
    pol, actor = policy_lib.load(work / "ckpt" / "policy" / "ours")
    obs, _ = runner.env.reset(seed=seed)
    z = runner.predictor.encode(obs["rgb"], obs["depth"], obs["mask"])
    key = jax.random.PRNGKey(3)
    got = pol.candidates(actor, 5)(z, 0.2, obs["mask"], key)
    assert got.shape == (6, 3) and np.all(np.abs(got) <= 1)
    np.testing.assert_allclose(got[0], pol.greedy(actor)(z, 0.2, obs["mask"]), atol=1e-6)
    assert np.abs(got[1:] - got[0]).max() > 1e-3
    runner.close()


def test_eval_checks_every_sac_runs_real_seed_range(tmp_path):
    """At evaluation the seeds each SAC run really used must lie in the training block, clear
    of the others, and a run without its record is an error, not a pass."""
    from dataclasses import replace

    from jpg.config import ConfigError
    from jpg.recipe import check_seeds, load_recipe

    r = load_recipe("train/smoke.toml")
    with pytest.raises(ConfigError, match="summary.json is missing"):
        check_seeds(r, tmp_path, require_sac=True)
    for name, span in (("ours", (2_000_000, 2_000_040)), ("sac_no_gsp", (2_500_000, 2_500_030))):
        (tmp_path / "sac" / name).mkdir(parents=True)
        (tmp_path / "sac" / name / "summary.json").write_text(json.dumps({"first_seed": span[0], "next_seed": span[1]}))
    check_seeds(r, tmp_path, require_sac=True)
    # ours ran past its block into the test scenes' seeds
    (tmp_path / "sac" / "ours" / "summary.json").write_text(
        json.dumps({"first_seed": 2_000_000, "next_seed": 3_000_001})
    )
    with pytest.raises(ConfigError, match="'sac \\(ours\\)' \\[2000000, 3000001\\) leave the train block"):
        check_seeds(r, tmp_path, require_sac=True)
    # ours ran into sac_no_gsp's scenes
    (tmp_path / "sac" / "ours" / "summary.json").write_text(
        json.dumps({"first_seed": 2_499_990, "next_seed": 2_500_005})
    )
    with pytest.raises(ConfigError, match="overlap the sac \\(ours\\) stage's seeds"):
        check_seeds(r, tmp_path, require_sac=True)
    check_seeds(replace(r, sac=replace(r.sac, first_seed=2_600_000)))  # before any run: first seeds only


def test_tau_rule_and_paired_statistics():
    sweep = [
        {"tau": 0.3, "tcr": 0.7, "apc": 0.5},
        {"tau": 0.6, "tcr": 0.8, "apc": 1.5},
        {"tau": 0.8, "tcr": 0.8, "apc": 1.2},
    ]
    assert evaluate.choose_tau(sweep, "max_tcr", 0.5) == 0.8  # the tie at 0.8 goes to fewer pushes
    assert evaluate.choose_tau(sweep, "fixed", 0.5) == 0.5
    # max_tcr_1se: the fewest pushes within one binomial standard error of the highest TCR
    flat = [
        {"tau": 0.7, "tcr": 0.854, "apc": 1.47, "episodes": 900},
        {"tau": 0.8, "tcr": 0.861, "apc": 1.83, "episodes": 900},
        {"tau": 0.9, "tcr": 0.859, "apc": 2.37, "episodes": 900},
        {"tau": 0.6, "tcr": 0.821, "apc": 1.25, "episodes": 900},
    ]
    assert evaluate.choose_tau(flat, "max_tcr", 0.5) == 0.8
    assert evaluate.choose_tau(flat, "max_tcr_1se", 0.5) == 0.7  # se 0.0116: 0.854 is within, 0.821 is not
    # at a TCR of 1 the error stays positive: one episode in 100 below is within, three are not
    top = {"tau": 0.9, "tcr": 1.0, "apc": 2.0, "episodes": 100}
    assert evaluate.choose_tau([top, {"tau": 0.7, "tcr": 0.99, "apc": 1.0, "episodes": 100}], "max_tcr_1se", 0.5) == 0.7
    assert evaluate.choose_tau([top, {"tau": 0.7, "tcr": 0.97, "apc": 1.0, "episodes": 100}], "max_tcr_1se", 0.5) == 0.9
    tight = [dict(q, episodes=90_000) for q in flat]  # se 0.0012: only the highest is within
    assert evaluate.choose_tau(tight, "max_tcr_1se", 0.5) == 0.8
    with pytest.raises(ValueError, match="needs each sweep point's 'episodes'"):
        evaluate.choose_tau(sweep, "max_tcr_1se", 0.5)
    with pytest.raises(ValueError, match="expected one of fixed, max_tcr, max_tcr_1se"):
        evaluate.choose_tau(sweep, "best", 0.5)
    text = evaluate.sweep_text([dict(q, gsr=q["tcr"], per_seed_tcr=[q["tcr"]]) for q in flat], "max_tcr", 0.5)
    assert "tau_rule max_tcr picks tau = 0.8" in text and "max_tcr_1se would pick 0.7" in text
    # a sweep without episode counts (older code) still names max_tcr's pick under another rule
    bare = [
        {"tau": q["tau"], "tcr": q["tcr"], "apc": q["apc"], "gsr": q["tcr"], "per_seed_tcr": [q["tcr"]]} for q in flat
    ]
    text = evaluate.sweep_text(bare, "fixed", 0.5)
    assert "picks tau = 0.5" in text and "max_tcr would pick 0.8" in text and "max_tcr_1se" not in text
    # exact McNemar: 10 discordant pairs, all one way: p = 2 / 2^10
    assert evaluate.mcnemar_exact(10, 0) == pytest.approx(2 / 1024)
    assert evaluate.mcnemar_exact(3, 3) == 1.0 and evaluate.mcnemar_exact(0, 0) == 1.0
    ours = [{"seed": i, "grasp_success": i < 8} for i in range(10)]
    other = [{"seed": i, "grasp_success": i < 5 or i == 9} for i in range(10)]
    q = evaluate.paired_tcr(ours, other)
    assert q["diff"] == pytest.approx(0.2) and q["n"] == 10 and (q["ours_only"], q["other_only"]) == (3, 1)
    assert q["mcnemar_p"] == pytest.approx(2 * (1 + 4) / 16)
    assert q["ci"][0] <= 0.2 <= q["ci"][1]
    with pytest.raises(ValueError, match="same scenes"):
        evaluate.paired_tcr(ours, other[::-1])


def test_replay_counts_what_the_pushes_moved(smoke_workdir, tmp_path, capsys):
    """``--replay`` replays a comparison's cached episodes: every push is counted once, the
    replayed P are the episodes' own, and an episode whose record does not match the scene
    (its points changed in the cache) is caught."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "eval"))
    argv = ["--workdir", str(work), "--methods", "heuristic_gsp,random_gsp", "--tau", "0.99", "--scenes", "3"]
    assert evaluate.main([*argv, "--replay", "--no-progress", "--json", str(tmp_path / "r.json")]) == 0
    assert "what the pushes did" in capsys.readouterr().out
    res = json.loads((tmp_path / "r.json").read_text())
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    for method in ("heuristic_gsp", "random_gsp"):
        r = res["replay"][method]
        pushes = sum(e["pushes"] for e in eps if e["method"] == method)
        assert pushes > 0 and r["pushes"] == pushes and np.sum(r["touch_vs_moved"]) == pushes
        assert r["p_differs"] == 0 and 0 <= r["still_unmoved"] <= r["still"] <= pushes
    # a cached episode whose pushes are not what the scene saw: the replay's P differ
    for e in eps:
        if e["method"] == "random_gsp" and e["pushes"]:
            e["points"] = [[-p for p in a] for a in e["points"]]
    (work / "eval" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))
    assert evaluate.main([*argv, "--replay", "--no-progress", "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["replay"]["random_gsp"]["p_differs"] > 0
    assert evaluate.main([*argv, "--replay", "--sweep"]) == 2
    assert "leave out --sweep" in capsys.readouterr().err


def test_report_names_the_budgets_of_the_methods_it_has():
    r = {"max_pushes": 5, "gated_max_pushes": 8}
    both = {**r, "methods": dict.fromkeys(["ours", "heuristic_gsp", "heuristic", "sac_no_gsp", "direct"])}
    want = "ours, heuristic_gsp push at most 8 times; heuristic and sac_no_gsp 5 times. "
    assert evaluate._budget_sentence(both) == want
    gated = {**r, "methods": dict.fromkeys(["ours", "random_gsp", "direct"])}
    assert evaluate._budget_sentence(gated) == "ours, random_gsp push at most 8 times. "
    old = {"max_pushes": 5, "methods": dict.fromkeys(["ours", "heuristic"])}  # before gated_max_pushes
    assert evaluate._budget_sentence(old) == "ours pushes at most 5 times; heuristic 5 times. "
    assert evaluate._budget_sentence({**r, "methods": {"direct": None}}) == ""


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
    assert res["methods"]["heuristic"]["apc"] <= recipe.eval.max_pushes
    # tau: chosen on the validation scenes by the rule, from the sweep recorded beside it
    t = res["tau"]
    assert t["rule"] == "max_tcr" and t["validation_scenes"] == recipe.eval.validation_scenes
    assert [q["tau"] for q in t["sweep"]] == sorted({*recipe.eval.sweep_taus, recipe.eval.tau_threshold})
    assert t["value"] == evaluate.choose_tau(t["sweep"], "max_tcr", recipe.eval.tau_threshold)
    eps = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    val = set(recipe.validation_seeds())
    assert {e["seed"] for e in eps if e["tau"] != t["value"]} <= val  # the sweep ran on validation scenes only
    assert not val & set(res["seeds"])
    # every method saw the same scenes: the first P of each seed is the same for all of them
    first = {}
    for e in eps:
        first.setdefault(e["seed"], set()).add(round(e["p"][0], 5))
    assert all(len(v) == 1 for v in first.values())
    # the gated methods stop pushing once P >= tau
    for e in eps:
        if e["method"] in ("ours", "heuristic_gsp", "random_gsp"):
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
    report = (smoke_workdir / "report.md").read_text()
    assert "paper: ours" in report and "| GSR |" in report and str(res["seeds"][0]) in report
    assert "McNemar" in report and "| heuristic_gsp |" in report


def test_interrupted_eval_resumes_with_the_same_episodes(smoke_workdir, tmp_path):
    """Half the cached episodes and a line cut mid-write: the rest run again and equal the originals."""
    import shutil

    from jpg.recipe import load_recipe

    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cache = work / "eval" / "episodes.jsonl"
    lines = cache.read_text().splitlines()
    keep = lines[: len(lines) // 2]
    cache.write_text("\n".join(keep) + "\n" + lines[len(keep)][:25])
    original = [json.loads(x) for x in lines]
    jobs = [(e["method"], e["seed"], e["tau"], e["max_pushes"]) for e in original]
    got = evaluate.run_jobs(work, recipe, jobs, progress=False)
    assert list(got.values()) == original  # deterministic: the re-run episodes are the same
    assert len([x for x in cache.read_text().splitlines() if x.startswith("{") and x.endswith("}")]) >= len(lines)


def test_results_recomputed_from_the_episode_records(smoke_workdir):
    """Every figure of results.json follows from eval/episodes.jsonl, recomputed here by hand."""
    from jpg.recipe import load_recipe

    res = json.loads((smoke_workdir / "eval" / "results.json").read_text())
    eps = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    for method, m in res["methods"].items():
        mine = [
            e for e in eps if e["method"] == method and e["tau"] == res["tau"]["value"] and e["seed"] in res["seeds"]
        ]
        assert sorted(e["seed"] for e in mine) == res["seeds"]
        grasps = [e for e in mine if e["grasped"]]
        n_succ = sum(1 for e in mine if e["grasp_success"])
        pushes = [len(e["points"]) for e in mine]
        rises = sum(1 for e in mine for i in range(len(e["p"]) - 1) if e["p"][i + 1] > e["p"][i])
        assert m["episodes"] == len(mine) and m["grasps"] == len(grasps) and m["successes"] == n_succ
        assert m["tcr"] == pytest.approx(n_succ / len(mine))
        assert m["gsr"] == pytest.approx(n_succ / len(grasps)) if grasps else math.isnan(m["gsr"])
        assert m["apc"] == pytest.approx(sum(pushes) / len(mine))
        assert m["psr"] == pytest.approx(rises / sum(pushes)) if sum(pushes) else math.isnan(m["psr"])
        assert m["out_of_workspace"] == sum(1 for e in mine if not e["grasped"])
        lo, hi = m["ci"]["tcr"]
        assert lo <= m["tcr"] <= hi
    val = set(load_recipe("train/smoke.toml").validation_seeds())
    for point in res["tau"]["sweep"]:
        mine = [e for e in eps if e["method"] == "ours" and e["tau"] == point["tau"] and e["seed"] in val]
        assert len(mine) == res["tau"]["validation_scenes"]
        assert point["tcr"] == pytest.approx(sum(e["grasp_success"] for e in mine) / len(mine))
        assert point["apc"] == pytest.approx(sum(len(e["points"]) for e in mine) / len(mine))


def test_cached_episodes_carry_their_methods_settings(smoke_workdir, tmp_path):
    """An episode is reused only under the settings it ran with: the heuristic's depth below
    the top, ours_critic's candidates, ours_resample's threshold. Another value, or a record
    written before the setting was recorded, runs again; the other methods' episodes stay."""
    import shutil
    from dataclasses import replace

    from jpg.recipe import load_recipe

    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cache = work / "eval" / "episodes.jsonl"
    cached = [json.loads(x) for x in cache.read_text().splitlines()]
    heur = [e for e in cached if e["method"] in ("heuristic", "heuristic_gsp")]
    assert {e["method"] for e in heur} == {"heuristic", "heuristic_gsp"} and all(
        e["heuristic_below_top_m"] == recipe.eval.heuristic_below_top_m for e in heur
    )
    jobs = [(e["method"], e["seed"], e["tau"], e["max_pushes"]) for e in cached]

    class Recording:  # an executor that runs nothing and records what it was given
        def __init__(self):
            self.jobs = []

        def map(self, fn, todo, init, init_args):
            self.jobs += list(todo)
            for m, s, t, n in todo:
                yield {
                    "method": m,
                    "seed": s,
                    "tau": t,
                    "max_pushes": n,
                    "new": True,
                    **{"pushes": 0, "p": [0.5], "points": [], "grasped": True, "grasp_success": True},
                    "out_of_workspace": False,
                    **evaluate.method_settings(m, init_args[1]),
                }

    ex = Recording()
    assert evaluate.run_jobs(work, recipe, jobs, progress=False, executor=ex) == {
        evaluate._key(j): e for j, e in zip(jobs, cached)
    }
    assert ex.jobs == []  # the same settings: everything from the cache

    deeper = replace(recipe, eval=replace(recipe.eval, heuristic_below_top_m=0.02))
    got = evaluate.run_jobs(work, deeper, jobs, progress=False, executor=ex)
    assert sorted(ex.jobs) == sorted((e["method"], e["seed"], e["tau"], e["max_pushes"]) for e in heur)
    assert all(bool(got[evaluate._key(j)].get("new")) == j[0].startswith("heuristic") for j in jobs)
    ex.jobs.clear()  # both values are in the cache now
    evaluate.run_jobs(work, recipe, jobs, progress=False, executor=ex)
    evaluate.run_jobs(work, deeper, jobs, progress=False, executor=ex)
    assert ex.jobs == []

    # a record from before the setting was recorded is not taken for one with it
    first = dict(heur[0])
    del first["heuristic_below_top_m"]
    legacy = [json.dumps(first if e == heur[0] else e) for e in cached]
    cache.write_text("\n".join(legacy) + "\n")
    job = (first["method"], first["seed"], first["tau"], first["max_pushes"])
    evaluate.run_jobs(work, recipe, [job], progress=False, executor=ex)
    assert ex.jobs == [job]

    key = ("ours_resample", 7, 0.5, 5)
    assert evaluate._cache_key(key, {"still_p": 0.01}) != evaluate._cache_key(key, {"still_p": 0.02})
    assert evaluate._cache_key(key, {}) != evaluate._cache_key(key, {"still_p": evaluate.STILL_P})
    assert evaluate.method_settings("ours_critic-seed1", recipe) == {"critic_candidates": recipe.eval.critic_candidates}
    assert evaluate.method_settings("ours", recipe) == {} == evaluate.method_settings("direct", recipe)
    # ours_contact's settings: a list among them, whose key survives the JSON a record is kept in
    contact = evaluate.method_settings("ours_contact-seed2", recipe)
    assert set(contact) == {"contact_candidates", "contact_corridor_m"}
    key = ("ours_contact-seed2", 7, 0.5, 5)
    assert evaluate._cache_key(key, json.loads(json.dumps(contact))) == evaluate._cache_key(key, contact)
    wider = {**contact, "contact_corridor_m": [0.03, *contact["contact_corridor_m"][1:]]}
    fewer = {**contact, "contact_candidates": 8}
    assert len({evaluate._cache_key(key, c) for c in (contact, wider, fewer)}) == 3

    # a comparison with a gated budget: the gated methods' jobs have it, the heuristic's not
    gated = replace(recipe, eval=replace(recipe.eval, gated_max_pushes=recipe.eval.max_pushes + 1))
    ex.jobs.clear()
    res = evaluate.compare(work, gated, ["ours", "heuristic", "random_gsp"], 0.9, 1, progress=False, executor=ex)
    assert sorted(j[0] for j in ex.jobs) == ["heuristic", "ours", "random_gsp"]
    assert all(j[3] == recipe.eval.max_pushes + (j[0] != "heuristic") for j in ex.jobs)
    assert (res["gated_max_pushes"], res["max_pushes"]) == (recipe.eval.max_pushes + 1, recipe.eval.max_pushes)
    assert f"push at most {recipe.eval.max_pushes + 1} times" in evaluate.compare_text(res)


def test_cached_episodes_are_reused_only_with_the_models_and_scene_they_ran_with(smoke_workdir, tmp_path):
    """After retraining in place (here: a GSP checkpoint saved again with other parameters),
    every cached episode runs again; on 2c54bda the old episodes were reused."""
    import shutil

    from jpg import ckpt
    from jpg.recipe import load_recipe

    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    cached = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    jobs = [(e["method"], e["seed"], e["tau"], e["max_pushes"]) for e in cached]
    prov = evaluate.provenance(work, recipe, {j[0] for j in jobs})
    assert all(e["provenance"] == prov[e["method"]] for e in cached)
    assert prov["ours"]["policy"] and prov["direct"]["policy"] is None and len(prov["ours"]["gsp"]) == 64

    class Recording:
        def __init__(self):
            self.jobs = []

        def map(self, fn, todo, init, init_args):
            self.jobs += list(todo)
            for m, s, t, n in todo:
                yield {"method": m, "seed": s, "tau": t, "max_pushes": n}

    nothing = Recording()
    evaluate.run_jobs(work, recipe, jobs, progress=False, executor=nothing)
    assert nothing.jobs == []  # the same models: every episode comes from the cache
    state = ckpt.restore(work / "ckpt" / "gsp")
    meta = ckpt.metadata(work / "ckpt" / "gsp")
    state["params"] = {k: {n: a + 1 for n, a in v.items()} for k, v in state["params"].items()}
    ckpt.save(work / "ckpt" / "gsp", meta["step"], state, meta["user"], keep=1)  # retrained in place
    again = Recording()
    evaluate.run_jobs(work, recipe, jobs, progress=False, executor=again)
    assert sorted(again.jobs) == sorted(set(jobs))


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--methods", ",", "--tau", "0.9"], "--methods names no method"),
        (["--methods", "ours,direct", "--tau", "nan"], "--tau must be a number in [0, 1]"),
        (["--methods", "ours,direct", "--tau", "0.9", "--candidates", "0"], "critic_candidates"),
        (["--methods", "ours,direct", "--tau", "0.9", "--workers", "5000"], "workers"),
    ],
)
def test_bad_command_line_values_are_one_line_errors(smoke_workdir, capsys, argv, words):
    before = (smoke_workdir / "eval" / "episodes.jsonl").read_bytes()
    assert evaluate.main(["--workdir", str(smoke_workdir), *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err and "Traceback" not in err
    assert (smoke_workdir / "eval" / "episodes.jsonl").read_bytes() == before
