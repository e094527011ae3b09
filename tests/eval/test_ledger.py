"""jpg.eval.ledger: the committed test ledger keeps its rule, the rule catches shared test
scenes without a reason, and a rerun of the same models on the same scenes is a reproduction."""

import json
import re

import pytest

from jpg.eval import ledger


def _line(run, scenes, reason=None, tau=0.8, date="2026-12-17"):
    models = {"run": run, "ae": None, "gsp": None, "policies": None}
    return {
        "date": date,
        "entry": None,
        "recipe": "train/x.toml",
        "models": models,
        "scenes": list(scenes),
        "n": scenes[1] - scenes[0] + 1,
        "rule": "max_tcr",
        "tau": tau,
        "commit": "abc",
        "reason": reason,
        "episodes": None,
    }


def test_the_committed_ledger_keeps_its_rule():
    lines = ledger.read()
    assert len(lines) >= 15 and all(list(x) == list(ledger.KEYS) for x in lines)
    assert ledger.problems(lines) == []
    # every test table the README reports names its scenes ("test scenes A-B"): each is in the
    # ledger, under one set of models, and no other models were reported on any of those scenes
    readme = (ledger.PROJECT_ROOT / "README.md").read_text()
    ranges = [[int(a), int(b)] for a, b in re.findall(r"test scenes\s+(\d{7})-(\d{7})", readme)]
    assert ranges, "the README names no test table's scenes"
    for scenes in ranges:
        mine = [x for x in lines if x["scenes"] == scenes]
        assert mine and len({json.dumps(x["models"], sort_keys=True) for x in mine}) == 1, scenes
        others = [x for x in lines if x["models"] != mine[0]["models"]]
        clash = [x for x in others if x["scenes"][0] <= scenes[1] and scenes[0] <= x["scenes"][1]]
        assert not clash, (scenes, clash)


def test_shared_test_scenes_without_a_reason_are_caught():
    first = _line("a", (3000100, 3000299))
    assert ledger.problems([first, _line("b", (3000400, 3000699))]) == []  # disjoint
    bad = ledger.problems([first, _line("b", (3000200, 3000399))])
    assert len(bad) == 1 and "line 2" in bad[0] and "other models (a)" in bad[0] and "expected a 'reason'" in bad[0]
    again = ledger.problems([first, _line("a", (3000100, 3000299), tau=0.7)])  # the same models, a second look
    assert len(again) == 1 and "the same models looked at" in again[0]
    assert ledger.problems([first, _line("b", (3000200, 3000399), reason="a regression check")]) == []


def test_append_adds_a_new_look_and_records_no_reproduction(tmp_path, capsys):
    work = tmp_path / "run"
    (work / "eval").mkdir(parents=True)
    (work / "recipe.json").write_text(json.dumps({"name": "smoke"}))
    models = {"run": "run", "ae": "1" * 64, "gsp": "2" * 64, "policies": {"ours": "3" * 64}}
    results = {
        "models": models,
        "commit": "abc123",
        "seeds": [3000100, 3000101, 3000102],
        "tau": {"rule": "max_tcr", "value": 0.9},
    }
    (work / "eval" / "results.json").write_text(json.dumps(results))
    path = tmp_path / "ledger.jsonl"
    assert ledger.append(work, path=path) == "added line 1"
    assert ledger.append(work, path=path).startswith("a reproduction of line 1")  # the same models and scenes
    assert len(ledger.read(path)) == 1
    retrained = dict(results, models=dict(models, gsp="4" * 64))
    (work / "eval" / "results.json").write_text(json.dumps(retrained))
    with pytest.raises(ValueError, match="other models \\(run\\) used"):
        ledger.append(work, path=path)  # other models on the same scenes, no reason
    assert ledger.append(work, reason="a check of a retrained GSP", path=path) == "added line 2"
    line = ledger.read(path)[1]
    assert line["scenes"] == [3000100, 3000102] and line["n"] == 3 and line["recipe"] == "train/smoke.toml"
    assert ledger.main(["check", "--ledger", str(path)]) == 0
    assert "2 lines, 0 problems" in capsys.readouterr().out
    (work / "eval" / "results.json").write_text(json.dumps({"seeds": [1], "tau": {}}))
    assert ledger.main(["append", "--workdir", str(work), "--ledger", str(path)]) == 2
    assert "lacks 'models'" in capsys.readouterr().err


def test_a_rerun_of_the_same_models_on_the_same_scenes_is_told_a_reproduction(tmp_path):
    models = {"run": "r", "ae": "1" * 64, "gsp": "2" * 64, "policies": {"ours": "3" * 64}}
    results = {
        "models": models,
        "commit": "abc",
        "seeds": [3000100, 3000101],
        "tau": {"rule": "max_tcr", "value": 0.8},
        "episodes_digest": "d" * 64,
    }
    assert ledger.reproduction(results, []) is None  # a first look
    line = ledger.line_of(results, "train/x.toml")
    assert line["episodes"] == "d" * 64 and list(line) == list(ledger.KEYS)
    assert (
        ledger.reproduction(results, [line])
        == f"a reproduction of test ledger line 1 ({line['date']}): its episodes are identical"
    )
    changed = dict(results, episodes_digest="e" * 64)
    assert "**its episodes differ**" in ledger.reproduction(changed, [line])
    assert "no digest to compare" in ledger.reproduction(results, [dict(line, episodes=None)])
    assert ledger.reproduction(dict(results, models=dict(models, gsp="4" * 64)), [line]) is None  # other models
    assert ledger.reproduction({"seeds": [1]}, [line]) is None  # results of older code
