"""jpg.eval.ledger: the committed ledger and the docs keep its rule; a look's kind is found
from the lines before it; other models on used test scenes are refused unless declared a
regression check; test episodes are read only inside a recorded look; a repeat adds nothing."""

import json
import re

import pytest

from jpg.eval import ledger
from jpg.eval.episodes import Job, run_jobs, runs_of
from jpg.recipe import EvalConfig, Recipe


def _line(run, scenes, look="auto", tau=0.8, recipe="train/x.toml", episodes=None, results=None, date="2026-12-22"):
    models = {"run": run, "ae": run * 64, "gsp": None, "policies": None}
    return {
        "date": date,
        "entry": None,
        "recipe": recipe,
        "models": models,
        "scenes": list(scenes),
        "n": scenes[1] - scenes[0] + 1,
        "rule": "max_tcr",
        "tau": tau,
        "commit": "abc",
        "look": look,
        "note": None,
        "episodes": episodes,
        "results": results,
    }


def test_the_committed_ledger_and_the_docs_keep_its_rule():
    lines = ledger.read()
    assert len(lines) >= 17 and all(list(x) == list(ledger.KEYS) for x in lines)
    assert {x["look"] for x in lines} <= set(ledger.LOOKS)
    assert ledger.problems(lines) == []
    assert ledger.docs_problems(lines) == []  # every test table of docs/results and the README is in it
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


def test_a_looks_kind_is_found_from_the_lines_before_it():
    first = dict(_line("a", (3000100, 3000299), episodes="e1", results="r1"), look="first look")
    before = [first]
    assert ledger.kind_of(_line("b", (3000400, 3000699)), before) == "first look"  # disjoint scenes
    assert ledger.kind_of(_line("a", (3000400, 3000699)), before) == "further look"  # the same models again
    assert ledger.kind_of(_line("a", (3000100, 3000299), tau=0.7), before) == "further look"
    assert ledger.kind_of(_line("a", (3000100, 3000299), episodes="e2"), before) == "reproduction"  # other episodes
    # the same episodes and results: a repeat, nothing to add; other results of them: a reanalysis
    assert ledger.kind_of(_line("a", (3000100, 3000299), episodes="e1", results="r1"), before) is None
    assert ledger.kind_of(_line("a", (3000100, 3000299), episodes="e1", results="r2"), before) == "reanalysis"
    # other models on used scenes: the same recipe again is a reproduction; another is refused ...
    assert ledger.kind_of(_line("b", (3000200, 3000399)), before) == "reproduction"
    with pytest.raises(ledger.Refused, match=r"overlap 3000100-3000299, which other models \(a, train/x.toml\)"):
        ledger.kind_of(_line("b", (3000200, 3000399), recipe="train/y.toml"), before)
    # ... unless declared a regression check, which a declared look always is
    declared = _line("b", (3000200, 3000399), recipe="train/y.toml", look="regression check")
    assert ledger.kind_of(declared, before) == "regression check"
    assert ledger.kind_of(_line("c", (3000400, 3000499), look="regression check"), before) == "regression check"


def test_problems_catch_a_wrong_kind_an_unknown_one_and_a_repeat():
    first = dict(_line("a", (3000100, 3000299), episodes="e1", results="r1"), look="first look")
    assert ledger.problems([first, dict(_line("b", (3000400, 3000699)), look="first look")]) == []
    bad = ledger.problems([first, dict(_line("b", (3000400, 3000699)), look="reproduction")])
    assert bad == ["line 2 (2026-12-22, b): says 'reproduction'; the lines before it make it 'first look'"]
    clash = ledger.problems([first, dict(_line("b", (3000200, 3000399), recipe="train/y.toml"), look="first look")])
    assert len(clash) == 1 and "says 'first look', but test scenes 3000200-3000399 overlap" in clash[0]
    assert "is not one of" in ledger.problems([dict(first, look="a quick peek")])[0]
    assert "repeats an earlier line" in ledger.problems([first, dict(first, look="reproduction")])[0]
    # a shared block (a first look on a used block) only on lines from before the ledger had kinds
    old = dict(_line("b", (3000200, 3000399), recipe="train/y.toml", date="2026-12-15"), look="shared block")
    assert ledger.problems([first, old]) == []
    assert ledger.problems([first, dict(old, date="2026-12-22")]) != []


def test_record_writes_the_ledger_and_the_runs_own_record_and_adds_no_repeat(tmp_path):
    at, work = tmp_path / "ledger.jsonl", tmp_path / "run"
    results = {
        "models": {"run": "run", "ae": "1" * 64, "gsp": "2" * 64, "policies": {"ours": "3" * 64}},
        "commit": "abc123",
        "seeds": [3000100, 3000101, 3000102],
        "tau": {"rule": "max_tcr", "value": 0.9},
        "episodes_digest": "d" * 64,
        "methods": {"ours": {"tcr": float("nan")}},
        "seconds": 12.0,
    }
    line = ledger.line_of(results, "train/smoke.toml")
    assert line["scenes"] == [3000100, 3000102] and line["n"] == 3 and list(line) == list(ledger.KEYS)
    assert ledger.record(line, at, workdir=work).startswith("a first look, line 1 of the test ledger")
    # the same table again, however long it took, and read back from its file (NaN as null): a repeat
    again = json.loads(json.dumps(dict(results, seconds=99.0, methods={"ours": {"tcr": None}})))
    assert ledger.record(ledger.line_of(again, "train/smoke.toml"), at, workdir=work).startswith(
        "a repeat of test ledger line 1"
    )
    assert len(ledger.read(at)) == 1 and len((work / "eval" / "test_looks.jsonl").read_text().splitlines()) == 1
    other = dict(results, models=dict(results["models"], gsp="4" * 64), episodes_digest="f" * 64)
    with pytest.raises(ledger.Refused):
        ledger.record(ledger.line_of(other, "train/other.toml"), at)
    assert len(ledger.read(at)) == 1  # a refused look writes nothing
    with pytest.raises(ValueError, match="cannot be declared"):
        ledger.record(ledger.line_of(other, "train/other.toml", look="first look"), at)
    msg = ledger.record(ledger.line_of(other, "train/other.toml", look="regression check"), at)
    assert msg.startswith("a regression check, line 2") and ledger.problems(ledger.read(at)) == []


def test_test_episodes_are_read_only_inside_a_recorded_look(tmp_path, monkeypatch):
    at = tmp_path / "ledger.jsonl"
    monkeypatch.setenv("JPG_TEST_LEDGER", str(at))
    recipe = Recipe()
    run = runs_of(recipe, "direct")[0]
    test_job = Job(run, recipe.seeds.test[0], 0.8, 5)
    with pytest.raises(RuntimeError, match="test scenes: they are read only inside jpg.eval.ledger.test_look"):
        run_jobs(tmp_path / "run", recipe, [test_job], progress=False)
    models = {"run": "run", "ae": "1" * 64, "gsp": None, "policies": {}}
    scenes = [recipe.seeds.test[0], recipe.seeds.test[0]]
    with pytest.raises(ZeroDivisionError):  # a look that fails records nothing
        with ledger.test_look(tmp_path / "run", models, "train/x.toml", scenes):
            ledger.check_open(tmp_path / "run", "these")  # open here: no error
            raise ZeroDivisionError("the body failed")
    assert ledger.read(at) == []
    with pytest.raises(RuntimeError, match="read only inside"):
        with ledger.test_look(tmp_path / "run", models, "train/x.toml", scenes):
            ledger.check_open(tmp_path / "other", "another run's jobs")  # a look is for its own run
    results = {"models": models, "commit": "c", "seeds": [scenes[0]], "tau": {"rule": "fixed", "value": 0.8}}
    with ledger.test_look(tmp_path / "run", models, "train/x.toml", scenes) as look:
        look["results"] = dict(results, episodes_digest="a" * 64)
    assert look["recorded"].startswith("a first look") and len(ledger.read(at)) == 1
    # other models of another recipe on those scenes are refused before anything is read
    with pytest.raises(ledger.Refused, match="declare the look"):
        with ledger.test_look(tmp_path / "run", dict(models, ae="2" * 64), "train/y.toml", scenes):
            raise AssertionError("the body of a refused look ran")


def test_the_docs_check_finds_a_test_table_the_ledger_lacks(tmp_path):
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "README.md").write_text("no tables\n")
    entry = tmp_path / "docs" / "results" / "x.md"
    table = "Once, on the 200 test scenes:\n\n| Metric | ours |\n|---|---|\n| TCR | 80 % |\n"
    entry.write_text(table)
    lines = [dict(_line("a", (3000100, 3000299)), look="first look")]
    assert ledger.test_tables(table) == [3]
    assert ledger.docs_problems(lines, tmp_path) == [
        "docs/results/x.md has a test table (line 3) but is no line's entry, in no entry's folder, "
        "and cites no ledger line"
    ]
    assert ledger.docs_problems([dict(lines[0], entry="docs/results/x.md")], tmp_path) == []
    entry.write_text(
        table + "\nThat is test ledger line 1, on test scenes 3,000,100-3,000,299 and 3,000,500-3,000,599.\n"
    )
    assert ledger.docs_problems(lines, tmp_path) == [
        "docs/results/x.md names test scenes 3000500-3000599, which no line of the ledger covers"
    ]
    entry.write_text("Validation only, the test scenes untouched:\n\n| tau | TCR |\n|---|---|\n")
    assert ledger.docs_problems(lines, tmp_path) == []
    assert ledger.docs_problems([dict(lines[0], entry="docs/results/gone.md")], tmp_path) == [
        "the ledger names docs/results/gone.md, which does not exist"
    ]


def test_the_command_line_appends_a_runs_table_and_checks_a_ledger(tmp_path, capsys):
    work = tmp_path / "run"
    (work / "eval").mkdir(parents=True)
    (work / "recipe.json").write_text(json.dumps({"name": "smoke"}))
    models = {"run": "run", "ae": "1" * 64, "gsp": "2" * 64, "policies": {"ours": "3" * 64}}
    results = {"models": models, "commit": "c", "seeds": [3000100, 3000101], "tau": {"rule": "max_tcr", "value": 0.9}}
    (work / "eval" / "results.json").write_text(json.dumps(results))
    path = tmp_path / "ledger.jsonl"
    assert ledger.main(["append", "--workdir", str(work), "--ledger", str(path), "--note", "by hand"]) == 0
    assert "a first look, line 1" in capsys.readouterr().out and ledger.read(path)[0]["note"] == "by hand"
    assert ledger.main(["check", "--ledger", str(path)]) == 0
    assert "1 lines, 0 problems" in capsys.readouterr().out
    path.write_text(path.read_text().replace('"first look"', '"further look"'))
    assert ledger.main(["check", "--ledger", str(path)]) == 1
    (work / "eval" / "results.json").write_text(json.dumps({"seeds": [1], "tau": {}}))
    assert ledger.main(["append", "--workdir", str(work), "--ledger", str(path)]) == 2
    assert "lacks 'models'" in capsys.readouterr().err


def test_a_recipe_may_declare_what_the_ledger_lets_it():
    from dataclasses import fields

    look = next(f for f in fields(EvalConfig) if f.name == "look")
    assert tuple(look.metadata["choices"]) == ledger.GIVEN
