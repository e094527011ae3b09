"""notebooks/gsp_losses.ipynb runs on the smoke workdir's latents, on a private copy of them,
and what it reports (losses.json and its printed table) agrees with its own predictions."""

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from jpg import gsp
from jpg.ablation import validation_halves
from jpg.config import from_dict

pytestmark = pytest.mark.slow  # CI runs them all; -m "not slow" skips them

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"

# every loss the notebook's introduction names, under the names the notebook gives them
LOSS_NAMES = [
    "focal g=0.5",
    "focal g=1",
    "focal g=2 (paper)",
    "focal g=5",
    "BCE",
    "class-weighted BCE",
    "label-smoothed BCE (0.1)",
    "pairwise AUC surrogate",
]

# appended to the in-memory notebook only: the predictions behind the reported figures
DUMP_PROBS = """
(WORKDIR / "eval_probs.json").write_text(
    json.dumps({"eval": EVAL, "probs": {k: np.asarray(v, np.float64).tolist() for k, v in probs.items()}})
)
"""


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


# ------------------------------------------------ independent numpy references
def _accuracy(y, p):
    return float(np.mean((p >= 0.5) == y.astype(bool)))


def _f1(y, p):
    y, pred = y.astype(bool), p >= 0.5
    tp, fp, fn = np.sum(pred & y), np.sum(pred & ~y), np.sum(~pred & y)
    return 0.0 if 2 * tp + fp + fn == 0 else float(2 * tp / (2 * tp + fp + fn))


def _auc(y, p):
    """Every success/failure pair, ties half: the definition, not a rank formula."""
    pos, neg = p[y == 1], p[y == 0]
    diff = pos[:, None] - neg[None, :]
    return float(np.mean((diff > 0) + 0.5 * (diff == 0)))


def _ece(y, p, bins=10):
    idx = np.clip((p * bins).astype(int), 0, bins - 1)
    total = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            total += sel.sum() * abs(y[sel].mean() - p[sel].mean())
    return float(total / len(y))


def _printed_table(nb) -> dict[str, list]:
    """The notebook's printed results table: name -> [accuracy, F1, AUC, ECE, "epochs/epochs"]."""
    cell = next(c for c in nb.cells if c.cell_type == "code" and "header =" in c.source)
    text = "".join(o.get("text", "") for o in cell.outputs if o.output_type == "stream")
    rows = {}
    for line in text.splitlines():
        for name in LOSS_NAMES:
            rest = line[len(name) :]
            if line.startswith(name) and rest[:1] == " " and len(rest.split()) == 5:
                *figures, epochs = rest.split()
                rows[name] = [float(v) for v in figures] + [epochs]
    return rows


def test_gsp_losses_notebook_runs_on_tiny_data(smoke_workdir, tmp_path, monkeypatch):
    # the notebook reads gsp/latents.npz and recipe.json and writes gsp/losses.json and
    # figures/gsp_losses.png: give it a copy, so the shared smoke workdir stays as it was
    before = _listing(smoke_workdir)
    work = tmp_path / "wd"
    (work / "gsp").mkdir(parents=True)
    shutil.copy2(smoke_workdir / "gsp" / "latents.npz", work / "gsp" / "latents.npz")
    # the smoke recipe, but with a learning rate at which the notebook's 3 quick epochs
    # (6 steps on 46 latents) train: with the recipe's 3 warm-up epochs the variants barely
    # leave their common initialisation, and some losses agree to ~3e-6
    recipe = json.loads((smoke_workdir / "recipe.json").read_text())
    recipe["gsp"].update(learning_rate=0.1, warmup_epochs=0)
    (work / "recipe.json").write_text(json.dumps(recipe))
    monkeypatch.setenv("JPG_WORKDIR", str(work))
    monkeypatch.setenv("JPG_NOTEBOOK_QUICK", "1")
    nb = nbformat.read(NOTEBOOKS / "gsp_losses.ipynb", as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(DUMP_PROBS))
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": os.getcwd()}}).execute()
    assert _listing(smoke_workdir) == before
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "learning_rate=0.1," in printed and "warmup_epochs=0," in printed  # it read our recipe

    out = json.loads((work / "gsp" / "losses.json").read_text())
    dump = json.loads((work / "eval_probs.json").read_text())
    lat = dict(np.load(work / "gsp" / "latents.npz"))
    assert out["split"] == dump["eval"] == "val"  # choices are made on validation, never on test
    assert "test split" not in printed  # nor is the test split read
    y = lat["y_val"]
    assert out["size"] == len(y) and 0 < y.sum() < len(y)
    assert list(out["results"]) == LOSS_NAMES == list(dump["probs"])

    # each reported figure, recomputed from the loss's own predictions
    probs = {k: np.asarray(v) for k, v in dump["probs"].items()}
    for name, r in out["results"].items():
        p = probs[name]
        assert p.shape == y.shape and np.all((p >= 0) & (p <= 1)), name
        assert r["accuracy"] == pytest.approx(_accuracy(y, p), abs=1e-6), name
        assert r["f1"] == pytest.approx(_f1(y, p), abs=1e-6), name
        assert r["auc"] == pytest.approx(_auc(y, p), abs=1e-6), name
        assert r["ece"] == pytest.approx(_ece(y, p), abs=1e-5), name
        assert len(r["epochs"]) == len(r["best_epoch"]) == 2, name  # cross-fitted: trained twice
        assert all(1 <= b <= e <= 3 for b, e in zip(r["best_epoch"], r["epochs"], strict=True)), name  # QUICK
    # ... and the printed table shows the same figures
    table = _printed_table(nb)
    assert list(table) == LOSS_NAMES
    for name, row in table.items():
        r = out["results"][name]
        np.testing.assert_allclose(row[:4], [r["accuracy"], r["f1"], r["auc"], r["ece"]], atol=6e-4, err_msg=name)
        assert row[4] == "/".join(map(str, r["epochs"])), name

    # the losses really differ: no two variants give the same predictions (the closest,
    # focal g=0.5 and class-weighted BCE, differ by ~2e-3), and their calibration differs
    for i, a in enumerate(LOSS_NAMES):
        for b in LOSS_NAMES[i + 1 :]:
            assert np.abs(probs[a] - probs[b]).max() > 1e-4, (a, b)
    eces = [r["ece"] for r in out["results"].values()]
    assert max(eces) - min(eces) > 0.01, eces

    # two variants retrained here from the recipe give the notebook's predictions: the
    # names label the losses they say
    base = from_dict(gsp.GSPConfig, json.loads((work / "recipe.json").read_text())["gsp"])
    base = replace(base, hidden=(32,), epochs=3, patience=2, batch_size=16)
    halves = validation_halves(len(y))
    for name, cfg in (("BCE", replace(base, loss="bce")), ("focal g=5", replace(base, loss="focal", focal_gamma=5.0))):
        p = np.zeros(len(y))
        for stop in (halves, ~halves):  # written out here, not through jpg.ablation's helper
            params, _ = gsp.train(cfg, lat["z_train"], lat["y_train"], lat["z_val"][stop], lat["y_val"][stop], False)
            p[~stop] = np.asarray(gsp.make_predict(gsp.make_model(cfg))(params, lat["z_val"][~stop]))
        np.testing.assert_allclose(p, probs[name], rtol=0, atol=1e-6, err_msg=name)

    assert (work / "figures" / "gsp_losses.png").stat().st_size > 5000


def test_without_a_workdir_the_notebook_reads_the_shipped_latents(monkeypatch):
    """A fresh install has no run: the notebook's data cells take jpg/weights/latents.npz
    (the shipped encoder's latents, float16) and the shipped GSP's settings."""
    from jpg import weights

    lat = weights.latents()
    assert {k: v.dtype for k, v in lat.items() if k[:2] in ("z_", "y_")} == dict.fromkeys(
        [f"{k}_{s}" for s in ("train", "val", "test") for k in ("z", "y")], np.float32
    )
    sizes = {s: len(lat[f"y_{s}"]) for s in ("train", "val", "test")}
    assert all(lat[f"z_{s}"].shape == (n, 128) and len(lat[f"seed_{s}"]) == n for s, n in sizes.items())
    assert not set(lat["seed_train"]) & set(lat["seed_val"]) and 0 < lat["y_val"].mean() < 1
    monkeypatch.delenv("JPG_WORKDIR", raising=False)
    nb = nbformat.read(NOTEBOOKS / "gsp_losses.ipynb", as_version=4)
    nb.cells = nb.cells[:4]  # set-up, data and the variants: no training
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": os.getcwd()}}).execute()
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "latents: shipped" in printed and f"attempts per split: {sizes}" in printed
    assert "hidden=(256, 256)" in printed  # the shipped GSP's settings, not the smoke recipe's
