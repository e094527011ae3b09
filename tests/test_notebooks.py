import json
import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def test_gsp_losses_notebook_runs_on_tiny_data(smoke_workdir, monkeypatch):
    monkeypatch.setenv("JPG_WORKDIR", str(smoke_workdir))
    monkeypatch.setenv("JPG_NOTEBOOK_QUICK", "1")
    nb = nbformat.read(NOTEBOOKS / "gsp_losses.ipynb", as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": os.getcwd()}}).execute()
    out = json.loads((smoke_workdir / "gsp" / "losses.json").read_text())
    assert len(out["results"]) == 8
    for r in out["results"].values():
        assert 0 <= r["accuracy"] <= 1 and 0 <= r["ece"] <= 1
    assert (smoke_workdir / "figures" / "gsp_losses.png").stat().st_size > 5000
