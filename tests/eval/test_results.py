"""jpg.eval.results: Table I as a typed record, written and read back as results.json."""

import json
import math

import numpy as np
import pytest

from jpg.eval.results import Results


def _row(tcr):
    return {"tcr": tcr, "gsr": tcr, "apc": 1.5, "psr": math.nan, "episodes": 4, "ci": {"tcr": [0.1, 0.9]}}


def test_results_go_to_standard_json_and_back():
    film = {"seed": 3000101, "pushes": 1, "p": [0.2, 0.6], "frames": [{"obs": np.zeros((2, 2, 3))}]}
    res = Results(methods={"ours": _row(0.75)}, seeds=[3000100, 3000101], tau={"value": 0.8}, filmstrip=film)
    res.seconds = 12.5
    out = res.to_json()
    text = json.dumps(out, allow_nan=False)  # standard JSON: NaN became null
    assert out["methods"]["ours"]["psr"] is None and "frames" not in out["filmstrip"] and out["seconds"] == 12.5
    back = Results.from_json(json.loads(text))
    assert back.methods["ours"]["tcr"] == 0.75 and back.filmstrip == {"seed": 3000101, "pushes": 1, "p": [0.2, 0.6]}
    assert back.to_json() == out
    assert back.summary() == {"ours": {"gsr": 0.75, "tcr": 0.75, "apc": 1.5, "psr": None, "episodes": 4}}
    assert res.filmstrip["frames"]  # the record in memory keeps its frames for the figure


def test_a_file_that_is_not_results_is_refused_naming_what_is_wrong(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"methods": {}, "seeds": [1]}))
    with pytest.raises(ValueError, match="results.json: lacks tau; not a results.json"):
        Results.from_json(path)
    path.write_text(json.dumps({"methods": {}, "seeds": [1], "tau": {}, "tcr_typo": 1}))
    with pytest.raises(ValueError, match="unknown keys tcr_typo"):
        Results.from_json(path)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="holds an object, got list"):
        Results.from_json(path)
    old = Results.from_json({"methods": {}, "seeds": [1], "tau": {"value": 0.5}})  # older code: fewer fields
    assert old.retry is None and old.ledger is None


def test_the_eval_stage_writes_a_results_file_that_reads_back(smoke_workdir):
    res = Results.from_json(smoke_workdir / "eval" / "results.json")
    assert res.models and res.commit and res.ledger and res.seconds > 0 and res.privileged == []
    assert res.calibration["method"] == "temperature"
    if res.filmstrip is not None:  # ours' episode on a test scene where it pushed, one of Table I's own
        assert res.filmstrip["pushes"] >= 1 and res.filmstrip["seed"] in res.seeds
        assert (smoke_workdir / "figures" / "filmstrip.png").is_file()
