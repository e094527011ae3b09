"""Trained weights shipped with the package, and the command that makes them.

``jpg.load_gsp()`` with no argument loads ``jpg/weights/{ae,gsp}`` (the encoder only, and
the calibrated GSP), and ``jpg.policy.load()`` (``jpg.policy.load(jpg.weights.POLICY)``) our push policy; the card
``jpg/weights/CARD.md`` says which recipe and run they come from and what they scored.

    python -m jpg.weights export --workdir runs/default [--out jpg/weights]

copies a finished run's inference parameters (the autoencoder's encoder, the GSP with
its calibration, the ``ours`` policy's actor and critic) in the project's checkpoint format and
writes the card from the run's recipe, ``gsp/metrics.json`` and ``eval/results.json``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from jpg import ckpt, files
from jpg.data import DataError
from jpg.eval.report import paired_table, table
from jpg.files import BusyError, WorkdirLock
from jpg.recipe import from_stored
from jpg.workdir import Workdir

HERE = Path(__file__).resolve().parent
POLICY = HERE / "policy" / "ours"
LATENTS = HERE / "latents.npz"  # the shipped encoder's latents of a data set, for notebooks
SPLITS = ("train", "val", "test")


def _fig(v) -> str:
    """A figure of a JSON file: null (undefined, standard JSON's NaN) is n/a."""
    return "n/a" if v is None else f"{v:.3f}"


def write_latents(data_dir: str | Path, out: str | Path = LATENTS, ae_dir: str | Path = HERE / "ae") -> Path:
    """Encode every split of a collected data set (a run's ``DIR/data``) with the shipped
    encoder and write ``{z_<split>}`` as float16 with ``{y, seed, policy}_<split>`` beside
    them: what a notebook on the GSP needs, without collecting and training first."""
    from jpg.stages import encode_data  # the training stages: only for this command

    lat = encode_data(Path(ae_dir), Path(data_dir))
    small = {k: v.astype(np.float16) if k.startswith("z_") else v for k, v in lat.items()}
    manifest = json.loads((Path(data_dir) / "manifest.json").read_text())
    source = {"collect": manifest.get("collect"), "ae_sha256": ckpt.metadata(ae_dir)["sha256"]}
    small["source"] = np.array(json.dumps(source))  # what was encoded, and by which encoder
    buf = io.BytesIO()
    np.savez_compressed(buf, **small)
    return files.write_bytes(out, buf.getvalue())


def latents(path: str | Path = LATENTS) -> dict[str, np.ndarray]:
    """The shipped latents (:func:`write_latents`) as float32, keyed as a run's
    ``gsp/latents.npz`` is: ``z_train``, ``y_train``, ``seed_train``, ``policy_train``, ..."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: python -m jpg.weights latents --data RUN/data writes it")
    with np.load(path) as d:
        need = [f"{k}_{s}" for s in SPLITS for k in ("z", "y", "seed", "policy")]
        missing = [k for k in need if k not in d.files]
        if missing:
            raise ValueError(f"{path} lacks {', '.join(missing)}: expected the arrays jpg.weights.write_latents writes")
        return {k: d[k].astype(np.float32) if k[:2] in ("z_", "y_") else d[k] for k in need}


def export(workdir: str | Path, out: str | Path = HERE, previous: str | None = None) -> Path:
    """Write ``out/{ae,gsp,policy/ours}`` and ``out/CARD.md`` from a finished run; ``previous``:
    a line for the card on the weights these replace (where to find them)."""
    wd, out = Workdir(workdir), Path(out)
    if not wd.root.is_dir():
        raise FileNotFoundError(f"{wd.root} is not a folder: expected a finished python -m jpg.train workdir")
    with WorkdirLock(wd.root, "python -m jpg.weights export"):
        return _export(wd, out, previous)


def shipped_seed(results: dict) -> tuple[int, str]:
    """Which training seed's policy ships (its index among the run's) and why: the one with
    the highest TCR on the validation scenes at the table's tau (``tau.sweep``'s
    ``per_seed_tcr``; ties to the first). Never the test table: that would choose on it."""
    tau = results["tau"]["value"]
    point = next((q for q in results["tau"].get("sweep") or [] if q["tau"] == tau), None)
    per = (point or {}).get("per_seed_tcr") or []
    if len(per) < 2:
        return 0, "the run's only training seed" if len(per) == 1 else "the run's first training seed"
    k = max(range(len(per)), key=lambda i: (per[i], -i))
    seeds = results.get("training_seeds") or list(range(len(per)))
    shown = ", ".join(f"seed {s} {t:.1%}" for s, t in zip(seeds, per))
    why = f"the highest validation TCR at tau {tau:g} on {results['tau']['validation_scenes']} scenes ({shown})"
    return k, why


def _shipped_policy(wd: Workdir, results: dict) -> Path:
    """The policy folder of the training seed that ships (:func:`shipped_seed`)."""
    recipe = from_stored(json.loads(wd.recipe.read_text()), source=str(wd.recipe))
    return wd.sac(recipe.sac_runs("ours")[shipped_seed(results)[0]].name).policy


PARTS = ("ae", "gsp", "policy/ours", "CARD.md")  # what an export writes under out/


def _export(wd: Workdir, out: Path, previous: str | None = None) -> Path:
    """Everything is built first (the card included) in a temporary folder inside ``out``, and
    only then swapped in, part by part: a failure leaves the old weights and their card as they
    were."""
    for d, what in ((wd.results, "eval"), (wd.recipe, "the run's recipe.json")):
        if not d.exists():
            raise FileNotFoundError(f"{d} is missing: the run's '{what}' stage has not finished")
    policy = _shipped_policy(wd, json.loads(wd.results.read_text()))
    for d, what in ((wd.ae, "ae"), (wd.gsp, "gsp"), (policy, "sac")):
        if not d.exists():
            raise FileNotFoundError(f"{d} is missing: the run's '{what}' stage has not finished")
    text = card(wd, previous)
    ae_meta = ckpt.metadata(wd.ae)
    params = ckpt.restore(wd.ae)["params"]
    out.mkdir(parents=True, exist_ok=True)
    files.remove_stale(out, ".export.tmp-*")
    tmp = out / f".export.tmp-{files.tmp_tag()}"
    try:
        ckpt.save(
            tmp / "ae",
            ae_meta["step"],
            {"params": {"encoder": params["encoder"]}},
            {**ae_meta["user"], "encoder_only": True},
            keep=1,
        )
        shutil.copytree(wd.gsp, tmp / "gsp")
        shutil.copytree(policy, tmp / "policy" / "ours")
        files.write_bytes(tmp / "CARD.md", text.encode())
        for part in PARTS:  # each part in one rename (an exchange where one is there already)
            new, old = tmp / part, out / part
            old.parent.mkdir(parents=True, exist_ok=True)
            if old.is_dir() and not old.is_symlink() and files.exchange(new, old):
                continue
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            os.replace(new, old)
        files.fsync_dir(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def card(wd: Workdir, previous: str | None = None) -> str:
    """The weights' card: where they come from and what they scored, from the run's own files."""
    recipe = json.loads(wd.recipe.read_text())
    gsp = json.loads(wd.gsp_metrics.read_text())
    results = json.loads(wd.results.read_text())
    t, cal = gsp["test"], gsp.get("calibration", {})
    tau = results["tau"]
    return "\n".join(
        [
            "# Shipped weights",
            "",
            f"From the run of recipe `{recipe['name']}` (`train/{recipe['name']}.toml`), made with "
            "`python -m jpg.weights export --workdir <its workdir>`.",
            "",
            "- `ae/`: the autoencoder's encoder (RGB-D + target mask, 64 x 64, to a 128-d latent);",
            "- `gsp/`: the grasp-success predictor with its calibration (`jpg.load_gsp()` loads both);",
            "- `policy/ours/`: our push policy's actor (`jpg.policy.load(jpg.weights.POLICY)`), and its critic "
            "when the run kept it (`jpg.policy.load_critic()`).",
            "",
            f"GSP on the test split ({gsp['sizes']['test']} attempts): accuracy {_fig(t['accuracy'])}, "
            f"F1 {_fig(t['f1'])}, AUC {_fig(t['auc'])}, ECE {_fig(t['ece'])} ({cal.get('method', 'no')} calibration "
            f"fitted on the validation split; ECE before {_fig(cal.get('ece_before'))}).",
            "",
            f"Table I of that run, {len(results['seeds'])} test scenes (seeds {results['seeds'][0]}-"
            f"{results['seeds'][-1]}), tau = {tau['value']:g} chosen by "
            f"'{tau['rule']}' on {tau['validation_scenes']} validation scenes:",
            "",
            table(results),
            "",
            paired_table(results),
            "",
            *_shipped_seed(results),
            *_policy_inputs(_shipped_policy(wd, results)),
            *([previous, ""] if previous else []),
        ]
    )


def _policy_inputs(folder: Path) -> list[str]:
    """The card's line on what the policy in ``folder`` reads, from its checkpoint's settings
    (the metadata alone: the card is written without JAX)."""
    if not folder.exists():
        return []
    pol = ckpt.metadata(folder)["user"]["policy"]
    sees = ["the latent z", "P"] if pol.get("uses_p", True) else ["the latent z"]
    if "heights" in pol:
        g = pol["heights"]["grid"]
        sees.append(f"the push box's heights ({g} x {g}, read off the depth image)")
    if pol.get("position"):
        sees.append("where the target is in the view")
    needs = "`greedy(actor)(z, p, mask, depth)`" if "heights" in pol else "`greedy(actor)(z, p, mask)`"
    return [f"The policy sees {', '.join(sees[:-1])} and {sees[-1]}: call it as {needs}.", ""]


def _shipped_seed(results: dict) -> list[str]:
    """The card's lines on the one training seed whose policy ships (the table averages them)."""
    per_seed = results.get("per_seed") or []
    if len(per_seed) < 2:
        return []
    k, why = shipped_seed(results)
    own = per_seed[k]
    if "ours" not in own.get("methods", {}):
        return []  # a run whose eval left ours out
    line = (
        f"The shipped policy is training seed {own['training_seed']}'s, one of the {len(per_seed)} "
        f"the table averages, chosen for {why}; on the test scenes its own TCR was "
        f"{own['methods']['ours']['tcr']:.1%}"
    )
    vs = own.get("paired", {}).get("heuristic_gsp")
    if vs:
        line += f", {100 * vs['diff']:+.1f} points against heuristic_gsp (McNemar p {vs['mcnemar_p']:.2g})"
    return [line + ".", ""]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jpg.weights", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("export", help="copy a finished run's inference weights and write their card")
    ex.add_argument("--workdir", required=True, help="a finished python -m jpg.train workdir")
    ex.add_argument("--out", default=str(HERE), help="where to write them (default: the package's jpg/weights)")
    ex.add_argument("--previous", help="a line for the card: the weights these replace, and where they stay")
    la = sub.add_parser("latents", help="encode a data set with the shipped encoder, for the notebooks")
    la.add_argument("--data", required=True, help="a collected data set (a run's DIR/data)")
    la.add_argument("--out", default=str(LATENTS), help=f"where to write them (default: {LATENTS})")
    args = parser.parse_args(argv)
    try:
        if args.command == "latents":
            out = write_latents(args.data, args.out)
            print(f"wrote {out}")
            return 0
        out = export(args.workdir, args.out, args.previous)
    except (FileNotFoundError, BusyError, ValueError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}/ae, gsp, policy/ours and CARD.md")
    return 0
