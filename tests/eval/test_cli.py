"""python -m jpg.evaluate (jpg.eval.cli): sweeps, comparisons and budgets on validation scenes,
plugins, and one-line errors."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jpg import evaluate
from jpg.eval import protocol


def test_validation_sweep_alone(smoke_workdir, tmp_path, capsys):
    """python -m jpg.evaluate --sweep: ours at every tau on validation scenes; no test scene runs."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    (work / "eval" / "episodes.jsonl").unlink()
    out = tmp_path / "sweep.json"
    assert evaluate.main(["--workdir", str(work), "--sweep", "--scenes", "3", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    recipe = json.loads((work / "recipe.json").read_text())
    taus = sorted(set(recipe["eval"]["sweep_taus"]) | {recipe["eval"]["tau_threshold"]})
    sweep = json.loads(out.read_text())["sweep"]
    assert [q["tau"] for q in sweep] == taus
    assert (
        f"picks tau = {protocol.choose_tau(sweep, recipe['eval']['tau_rule'], recipe['eval']['tau_threshold']):g}"
        in text
    )
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    first = recipe["seeds"]["validation"][0]
    assert sorted({e["seed"] for e in eps}) == [first, first + 1, first + 2]
    assert len(eps) == 3 * len(taus) * len(recipe["training_seeds"])
    by_tau = {t: [e for e in eps if e["tau"] == t] for t in taus}
    assert sweep[0]["tcr"] == np.mean([e["grasp_success"] for e in by_tau[taus[0]]])
    assert evaluate.main(["--workdir", str(work), "--sweep", "--scenes", "0"]) == 2
    # any gated method, each at every tau, each with its own tau by the recipe's rule
    argv = ["--workdir", str(work), "--sweep", "--scenes", "3", "--no-progress", "--methods", "ours,heuristic_gsp"]
    assert evaluate.main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    both = json.loads(out.read_text())["sweeps"]
    assert both["ours"] == sweep and [q["tau"] for q in both["heuristic_gsp"]] == taus
    assert "validation sweep of heuristic_gsp" in text and "validation sweep of ours" in text
    heur = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    assert len([e for e in heur if e["method"] == "heuristic_gsp"]) == 3 * len(taus)
    assert evaluate.main(["--workdir", str(work), "--sweep", "--methods", "heuristic"]) == 2  # not gated
    assert "not one" in capsys.readouterr().err

    # two runs, paired by validation scene at their own taus: a copy of the same run ties
    twin = tmp_path / "twin"
    shutil.copytree(work, twin)
    argv = ["--workdir", str(work), "--sweep", "--scenes", "3", "--no-progress", "--against", str(twin)]
    assert evaluate.main([*argv, "--json", str(out)]) == 0
    res = json.loads(out.read_text())["against"]
    assert res["a"]["tau"] == res["b"]["tau"] and res["diff"] == 0.0 and res["tcr"]["a"] == res["tcr"]["b"]
    assert [d["n"] for d in res["per_seed"]] == [3] * len(recipe["training_seeds"])
    assert all(d["mcnemar_p"] == 1.0 for d in res["per_seed"])
    assert res["ci_scenes"] == [0.0, 0.0] and res["p_scenes"] == 1.0  # over seeds and scenes: a tie
    printed = capsys.readouterr().out
    assert "mean over seeds: +0.0 points" in printed and "p_scenes = 1" in printed
    # other validation scenes cannot be paired
    shifted = json.loads((twin / "recipe.json").read_text())
    shifted["seeds"]["validation"][0] += 1
    (twin / "recipe.json").write_text(json.dumps(shifted))
    assert evaluate.main(argv) == 2
    assert "must share their validation scenes" in capsys.readouterr().err
    assert evaluate.main(["--workdir", str(work), "--against", str(twin)]) == 2


def test_gated_push_budget_on_validation(smoke_workdir, tmp_path, capsys):
    """eval.gated_max_pushes is the budget of the gated methods only, beyond the scene's own
    cap; --sweep --gated-max-pushes N --against the same workdir compares two budgets, and an
    episode that ended within the smaller budget is the same under the larger one."""
    from jpg.config import from_dict
    from jpg.recipe import Recipe
    from jpg.sim.config import load_scene

    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    recipe = from_dict(Recipe, json.loads((work / "recipe.json").read_text()))
    small, big = recipe.eval.max_pushes, load_scene(recipe.collect.scene).max_pushes + 1  # beyond the scene's cap
    out = tmp_path / "budget.json"
    argv = ["--workdir", str(work), "--sweep", "--scenes", "2", "--no-progress", "--against", str(work)]
    png = tmp_path / "frontier.png"
    assert evaluate.main([*argv, "--gated-max-pushes", str(big), "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads(out.read_text())["against"]
    assert (res["a"]["gated_max_pushes"], res["b"]["gated_max_pushes"]) == (big, small)
    assert f"at most {big} pushes) against ours of" in text and "--against" in text
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    ours = {(e["seed"], e["tau"], e["max_pushes"]): e for e in eps if e["method"] == "ours"}
    longer = [e for (s, t, n), e in ours.items() if n == big]
    assert longer and all(len(e["points"]) <= big for e in longer)
    assert max(len(e["points"]) for e in longer) == big  # past the scene's cap: the eval's env allows it
    for e in longer:
        short = ours[(e["seed"], e["tau"], small)]
        if len(short["points"]) < small or short["p"][-1] >= e["tau"] or short["out_of_workspace"]:
            assert (e["points"], e["p"], e["grasp_success"]) == (short["points"], short["p"], short["grasp_success"])
        else:  # the smaller budget ran out: the larger one goes on from the same pushes
            assert e["points"][:small] == short["points"] and e["p"][: small + 1] == short["p"]
    assert evaluate.main(["--workdir", str(work), "--plot", str(png)]) == 2
    assert "--plot works on sweeps: give --sweep too" in capsys.readouterr().err
    assert evaluate.main([*argv, "--gated-max-pushes", "51"]) == 2
    assert "--gated-max-pushes must be in [0, 50], got 51" in capsys.readouterr().err


def test_compare_on_validation_scenes(smoke_workdir, tmp_path, capsys):
    """python -m jpg.evaluate: ours against the gated ablations on validation scenes only, paired."""
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data"))
    out = tmp_path / "cmp.json"
    recipe = json.loads((work / "recipe.json").read_text())
    test_block = range(recipe["seeds"]["test"][0], recipe["seeds"]["test"][1] + 1)
    cached = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    before_test = sum(e["seed"] in test_block for e in cached)
    argv = ["--workdir", str(work), "--methods", "ours,heuristic_gsp,random_gsp", "--scenes", "2", "--no-progress"]
    assert evaluate.main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ours - heuristic_gsp" in text and "ours - random_gsp" in text
    res = json.loads(out.read_text())
    first = recipe["seeds"]["validation"][0]
    assert res["scenes"] == [first, first + 1] and res["block"] == "validation"
    assert res["tau"] == json.loads((work / "eval" / "results.json").read_text())["tau"]["value"]
    table = res["per_seed"][0]
    assert {m: v["episodes"] for m, v in table["methods"].items()} == {"ours": 2, "heuristic_gsp": 2, "random_gsp": 2}
    assert table["paired"]["heuristic_gsp"]["n"] == 2
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    budget = res["gated_max_pushes"]
    here = [
        (e["method"], e["seed"])
        for e in eps
        if e["tau"] == res["tau"] and e["max_pushes"] == budget and "case" not in e and first <= e["seed"] <= first + 1
    ]
    want = {(m, s) for m in ("ours", "heuristic_gsp", "random_gsp") for s in (first, first + 1)}
    assert want <= set(here) and len(set(here)) == len(here)  # one record per method and scene
    # the comparison played no test scene: the test block's records are the eval stage's
    assert sum(e["seed"] in test_block for e in eps) == before_test

    # a plugin's method: loaded with --plugin, here and in the workers
    assert evaluate.main(["--workdir", str(work), "--methods", "ours,ours_resample", "--no-progress"]) == 2
    assert "unknown method 'ours_resample'" in capsys.readouterr().err
    plugin = str(Path(__file__).resolve().parents[2] / "experiments" / "ours_resample.py")
    spawned = json.loads((work / "recipe.json").read_text())
    spawned["run"]["executor"] = "local"  # two spawned workers, which must load the plugin themselves
    (work / "recipe.json").write_text(json.dumps(spawned))
    assert evaluate.main([*argv[:3], "ours,ours_resample", *argv[4:], "--plugin", plugin, "--workers", "2"]) == 0
    assert "ours - ours_resample" in capsys.readouterr().out
    eps = [json.loads(x) for x in (work / "eval" / "episodes.jsonl").read_text().splitlines()]
    resampled = [e for e in eps if e["method"] == "ours_resample"]
    assert len(resampled) == 2 and all(len(e["extras"]["resampled"]) == e["pushes"] for e in resampled)

    assert evaluate.main(["--workdir", str(work), "--methods", "ours,ours-seed1", "--no-progress"]) == 2
    assert "a method, not a run" in capsys.readouterr().err
    assert evaluate.main([*argv, "--scenes", "0"]) == 2
    assert "--scenes must be at least 1" in capsys.readouterr().err
    assert evaluate.main(["--workdir", str(tmp_path / "none")]) == 2
    assert "not a python -m jpg.train workdir" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--methods", ",", "--tau", "0.9"], "--methods names no method"),
        (["--methods", "ours,direct", "--tau", "nan"], "--tau must be a number in [0, 1]"),
        (["--methods", "ours,direct", "--tau", "0.9", "--workers", "5000"], "workers"),
    ],
)
def test_bad_command_line_values_are_one_line_errors(smoke_workdir, capsys, argv, words):
    before = (smoke_workdir / "eval" / "episodes.jsonl").read_bytes()
    assert evaluate.main(["--workdir", str(smoke_workdir), *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err and "Traceback" not in err
    assert (smoke_workdir / "eval" / "episodes.jsonl").read_bytes() == before
