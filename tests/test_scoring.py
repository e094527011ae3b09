"""jpg.scoring: a GSP's figures on a split of a collected data set."""

import pytest

import jpg
from jpg import data


@pytest.fixture(scope="module")
def predictor(smoke_workdir):
    return jpg.load_gsp(smoke_workdir)


def test_score_on_a_data_split_matches_the_gsp_stage(predictor, smoke_workdir, tmp_path, capsys):
    """python -m jpg.scoring: the run's GSP on its own val split gives the stage's metrics."""
    import json

    from jpg.scoring import main, score

    stage = json.loads((smoke_workdir / "gsp" / "metrics.json").read_text())["val"]
    got = score(predictor, smoke_workdir / "data", "val")
    for k in ("auc", "accuracy", "ece"):
        assert abs(got["all"][k] - stage[k]) < 1e-4, k
    d = data.load(smoke_workdir / "data", "val")
    assert got["all"]["n"] == len(d["label"]) and got["all"]["positives"] == int(d["label"].sum())
    parts = [got[g]["n"] for g in ("unpushed", "random pushes") if g in got]
    assert sum(parts) == got["all"]["n"] and "policy pushes" not in got  # a first round: no policy
    out = tmp_path / "score.json"
    argv = ["--workdir", str(smoke_workdir), "--data", str(smoke_workdir / "data")]
    assert main([*argv, "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(json.dumps(got))
    assert "AUC" in capsys.readouterr().out
    assert main(["--workdir", str(smoke_workdir), "--data", str(tmp_path / "none")]) == 2
    assert "manifest.json is missing" in capsys.readouterr().err
