"""``python -m jpg.ablation``: the autoencoder's input options, compared on the validation split.

Two options of ``[ae]`` depart from the paper: ``align_to_target`` (the view centred on the
target's mask and turned to its long axis) and ``aux_gsp_weight`` (a success head on the
latent while the autoencoder trains). This command trains the autoencoder and the GSP
once per variant of those options, on the data of a finished run (its ``data/`` is linked,
not collected again), and compares the GSPs on that run's **validation split** only. (Each
variant's ``gsp`` stage writes its test metrics, as every run's does; the comparison does
not read them, and nothing here is chosen on them.)

Each variant is an ordinary workdir (``OUT/<variant>``) that ``python -m jpg.train`` made
with the base recipe and that variant's ``[ae]`` changes, through the stages ``ae`` and
``gsp``; an interrupted ablation continues where it stopped, a finished variant is skipped.

The GSP stage stops early on the validation split's AUC, which flatters that AUC a little.
So the comparison scores every validation attempt *cross-fitted*: the GSP is trained twice
on the variant's training latents, stopping early on one half of the validation split and
scoring the other half (a fixed split by attempt, the same for every variant), and each
attempt's P comes from the model that did not stop on it. The AUC difference of each
variant against the base recipe's options is paired by attempt, with a bootstrap 95 %
interval. Written: ``OUT/NAME.json``, ``OUT/NAME.md`` and ``OUT/NAME.png`` (``--name``,
default ``ablation``), so comparisons of other variants in the same ``OUT`` sit side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np

from jpg import calibration, metrics, plots
from jpg import files as files_lib
from jpg import gsp as gsp_lib
from jpg.config import ConfigError, from_dict, to_dict
from jpg.recipe import Recipe, from_stored
from jpg.workdir import Workdir

# name -> the [ae] options it changes from the base recipe's ("recipe": none)
VARIANTS: dict[str, dict] = {
    "recipe": {},
    "no_aux": {"aux_gsp_weight": 0.0},
    "whole_view": {"align_to_target": False},
    "paper": {"align_to_target": False, "aux_gsp_weight": 0.0},
}
BOOTSTRAP = 2000
SHOWN = ("align_to_target", "aux_gsp_weight")  # the [ae] options every row of the report shows


def parse_variant(text: str) -> tuple[str, dict]:
    """``name`` (one of :data:`VARIANTS`) or ``name:key=value,key=value`` (values as TOML scalars)."""
    name, _, spec = text.partition(":")
    if not name.isidentifier():
        raise ValueError(f"variant name {name!r} must be an identifier (letters, digits, _)")
    if not spec:
        if name not in VARIANTS:
            raise ValueError(f"unknown variant {name!r}: expected one of {sorted(VARIANTS)} or name:key=value,...")
        return name, dict(VARIANTS[name])
    changes = {}
    for item in spec.split(","):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"variant {name!r}: {item!r} is not key=value")
        try:
            changes[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"variant {name!r}: the value of {key!r} ({value!r}) is not a TOML scalar: {e}") from e
    return name, changes


def variant_recipe(base: dict, name: str, changes: dict) -> Recipe:
    """The base recipe (a ``recipe.json`` dict) with ``changes`` to its ``[ae]``, validated."""
    d = json.loads(json.dumps(base))
    d["ae"] = {**d.get("ae", {}), **changes}
    d["name"] = f"{d.get('name', 'run')}+ae:{name}"
    return from_dict(Recipe, d, source=f"variant {name!r}")


def link_data(src: Workdir, dst: Workdir) -> None:
    """``dst``'s data and finished collect stage are the base run's (hard links where possible)."""
    if not src.stage_done("collect").is_file():
        raise FileNotFoundError(f"{src.root}: its collect stage has not finished ({src.stage_done('collect')})")
    if not dst.data.exists():  # linked into a temporary folder, then renamed: never half there
        tmp = dst.root / "data.linking"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for f in sorted(src.data.iterdir()):
            if f.is_file():
                try:
                    os.link(f, tmp / f.name)
                except OSError:
                    shutil.copy2(f, tmp / f.name)
        tmp.rename(dst.data)
    if not dst.stage_done("collect").is_file():  # after the data, so a finished collect means both
        dst.stage_done("collect").parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src.stage_done("collect"), dst.stage_done("collect"))


def cross_fitted_logits(cfg: gsp_lib.GSPConfig, lat, halves: np.ndarray) -> tuple[np.ndarray, list[dict]]:
    """Each validation attempt's logit from the GSP that stopped early on the other half
    (``halves``: a boolean mask of the validation split), and the two trainings' histories."""
    logits = gsp_lib.make_logits(gsp_lib.make_model(cfg))
    out = np.zeros(len(lat["y_val"]), np.float32)
    hists = []
    for stop in (halves, ~halves):
        params, hist = gsp_lib.train(cfg, lat["z_train"], lat["y_train"], lat["z_val"][stop], lat["y_val"][stop], False)
        out[~stop] = np.asarray(logits(params, lat["z_val"][~stop]))
        hists.append(hist)
    return out, hists


def validation_halves(n: int) -> np.ndarray:
    """The fixed split of a validation split of ``n`` attempts into two halves (by attempt)."""
    return np.random.default_rng(0).random(n) < 0.5


def _auc(y: np.ndarray, s: np.ndarray) -> float:
    return float(metrics.auc_roc(y, s))


def paired_auc(y: np.ndarray, a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> dict:
    """AUC(a) - AUC(b) on the same attempts, with a bootstrap 95 % interval over attempts."""
    diffs = []
    for _ in range(BOOTSTRAP):
        i = rng.integers(0, len(y), len(y))
        if y[i].min() != y[i].max():
            diffs.append(_auc(y[i], a[i]) - _auc(y[i], b[i]))
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {"diff": _auc(y, a) - _auc(y, b), "ci": [float(lo), float(hi)], "n": int(len(y))}


def compare(out: Path, names: list[str], reference: str, changes: dict | None = None) -> dict:
    """The variants' validation figures and their paired AUC differences against ``reference``
    (``changes``: each variant's ``[ae]`` changes, shown beside the two options always shown)."""
    changes = changes or {}
    rows, scores, y = {}, {}, None
    halves = None
    for name in names:
        wd = Workdir(out / name)
        recipe = from_stored(json.loads(wd.recipe.read_text()), source=str(wd.recipe))
        lat = dict(np.load(wd.latents))
        if y is None:
            y = lat["y_val"]
            halves = validation_halves(len(y))
        elif not np.array_equal(y, lat["y_val"]):
            raise ValueError(f"{wd.root}: its validation split differs from {names[0]}'s (not the same data)")
        s, _ = cross_fitted_logits(recipe.gsp, lat, halves)
        cal = calibration.fit(recipe.gsp.calibration, s, y)  # a figure of the cross-fitted scores, val only
        stage = json.loads(wd.gsp_metrics.read_text())
        ae_report = json.loads(wd.stage_done("ae").read_text())
        rows[name] = {
            "ae": {k: v for k, v in to_dict(recipe.ae).items() if k in SHOWN or k in changes.get(name, {})},
            "val_auc_cross_fitted": _auc(y, s),
            "val_ece_cross_fitted": float(metrics.expected_calibration_error(y, np.asarray(calibration.apply(cal, s)))),
            "val_auc_stage": stage["val"]["auc"],
            "ae_minutes": ae_report["wall_seconds"] / 60,
        }
        scores[name] = s
    rng = np.random.default_rng(1)
    for name in names:
        if name != reference:
            rows[name]["vs_" + reference] = paired_auc(y, scores[name], scores[reference], rng)
    return {"validation_attempts": int(len(y)), "reference": reference, "variants": rows}


def report(res: dict) -> str:
    ref = res["reference"]
    lines = [
        f"# Autoencoder ablation: {res['validation_attempts']} validation attempts (no test figure is used)",
        "",
        "AUC and ECE of cross-fitted P (each half of the validation split scored by the GSP that stopped early",
        "on the other half); ECE after the recipe's calibration fitted on those scores. The stage's AUC stopped",
        "early on the whole split.",
        "",
        f"| variant | [ae] | val AUC | AUC - {ref} [95%] | val ECE | stage's val AUC | ae minutes |",
        "|---|---|---:|---|---:|---:|---:|",
    ]
    for name, r in res["variants"].items():
        d = r.get("vs_" + ref)
        diff = f"{d['diff']:+.4f} [{d['ci'][0]:+.4f}, {d['ci'][1]:+.4f}]" if d else "-"
        ae = ", ".join(f"{k} = {v}" for k, v in r["ae"].items())
        lines.append(
            f"| {name} | {ae} | {r['val_auc_cross_fitted']:.4f} | {diff} | {r['val_ece_cross_fitted']:.3f} "
            f"| {r['val_auc_stage']:.4f} | {r['ae_minutes']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    names = list(res["variants"])
    ref = res["reference"]
    fig, ax = plots.subplots(figsize=(6, 3.2))
    for i, n in enumerate(names):
        r = res["variants"][n]
        d = r.get("vs_" + ref, {"diff": 0.0, "ci": [0.0, 0.0]})
        ax.errorbar([i], [d["diff"]], yerr=[[d["diff"] - d["ci"][0]], [d["ci"][1] - d["diff"]]], fmt="o", capsize=4)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel(f"val AUC - {ref}'s")
    ax.set_title(f"[ae] variants, {res['validation_attempts']} validation attempts\n(cross-fitted; 95% bootstrap)")
    plots.save(fig, path)


def run(base: Path, out: Path, variants: list[tuple[str, dict]], progress: bool = True, name: str = "ablation") -> dict:
    """Train every variant (resumable) and compare them; the first variant is the reference.
    The comparison is written to ``out/<name>.{json,md,png}``."""
    if not name.replace("-", "_").isidentifier():
        raise ValueError(f"--name {name!r} must be a plain file name (letters, digits, _ and -)")
    from jpg import train

    src = Workdir(base)
    if not src.recipe.is_file():
        raise FileNotFoundError(f"{base}: not a python -m jpg.train workdir (no {src.recipe.name})")
    base_recipe = json.loads(src.recipe.read_text())
    recipes = {name: variant_recipe(base_recipe, name, changes) for name, changes in variants}  # all checked first
    if len(recipes) != len(variants):
        raise ValueError(f"variant names repeat: {[n for n, _ in variants]}")
    for variant, recipe in recipes.items():
        wd = Workdir(out / variant)
        print(f"== variant {variant}: {to_dict(recipe.ae)}", flush=True)
        link_data(src, wd)
        train.run(recipe, wd.root, stages=("ae", "gsp"), progress=progress)
    res = compare(out, list(recipes), variants[0][0], dict(variants))
    res["base"] = str(base)
    files_lib.write_json(out / f"{name}.json", res)
    files_lib.write_bytes(out / f"{name}.md", report(res).encode())
    plot(res, out / f"{name}.png")
    return res


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m jpg.ablation",
        description="Train the autoencoder and GSP once per [ae] variant on a finished run's data and compare "
        "them on its validation split (no test figure is used).",
    )
    parser.add_argument("--base", required=True, help="a python -m jpg.train workdir whose collect stage finished")
    parser.add_argument("--out", required=True, help="a folder for the variants' workdirs (outside the checkout)")
    parser.add_argument(
        "--variant",
        action="append",
        help=f"repeatable; one of {sorted(VARIANTS)} or name:key=value,... (the first is the reference; "
        "default: recipe, no_aux, whole_view, paper)",
    )
    parser.add_argument("--name", default="ablation", help="the report's file name in --out (default: ablation)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        variants = [parse_variant(v) for v in (args.variant or list(VARIANTS))]
        res = run(Path(args.base), Path(args.out), variants, progress=not args.no_progress, name=args.name)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
