"""``python -m jpg.train``: every stage of a recipe, each resumable, outputs under a workdir.

Stages so far: ``collect`` (labelled grasp attempts), ``ae`` (the autoencoder) and
``gsp`` (the grasp-success predictor); the SAC and evaluation stages join them with
their issues. A finished stage leaves ``WORKDIR/stages/<stage>.json`` and is skipped
when the command runs again; an interrupted one continues from what it saved.

Workdir::

    data/                 shards + manifest (collect)
    ckpt/ae_train/        autoencoder training state, every epoch (for resuming)
    ckpt/ae/              the trained autoencoder's parameters
    ckpt/gsp/             the trained GSP's parameters; with ckpt/ae: jpg.load_gsp(WORKDIR)
    gsp/latents.npz       the latents and labels of every split (for notebooks)
    gsp/metrics.json      test-split accuracy, F1, AUC, ECE and the training history
    figures/gsp_accuracy.png   the paper's Fig. 3
    stages/*.json         what each finished stage reported
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from jpg.autoencoder import AEConfig
from jpg.config import ConfigError, load_toml, to_dict
from jpg.data import CollectConfig
from jpg.gsp import GSPConfig

RECIPES_DIR = Path(__file__).resolve().parents[1] / "train"
STAGES = ("collect", "ae", "gsp")


@dataclass(frozen=True)
class Recipe:
    """A training recipe (``train/*.toml``): one section per stage."""

    name: str = "default"
    collect: CollectConfig = field(default_factory=CollectConfig)
    ae: AEConfig = field(default_factory=AEConfig)
    gsp: GSPConfig = field(default_factory=GSPConfig)


def load_recipe(path: str | Path) -> Recipe:
    """Load a recipe and check what can be checked before any work starts."""
    from jpg.sim.config import load_scene, resolve_scene

    path = Path(path)
    if not path.is_file() and (RECIPES_DIR.parent / path).is_file():
        path = RECIPES_DIR.parent / path
    recipe = load_toml(Recipe, path)
    scene = resolve_scene(recipe.collect.scene)
    if not Path(scene).is_file():
        raise ConfigError(f"{path}: 'collect.scene' names {recipe.collect.scene}, which does not exist")
    cam = load_scene(scene).camera
    n = len(recipe.ae.channels)
    if cam.width % (1 << n) or cam.height % (1 << n):
        raise ConfigError(
            f"{path}: 'ae.channels' has {n} patch layers, so the camera image ({cam.width} x {cam.height}) "
            f"must be divisible by {1 << n}"
        )
    c = recipe.collect
    if c.val_percent + c.test_percent >= 100:
        raise ConfigError(f"{path}: 'collect.val_percent' + 'collect.test_percent' must leave a training split")
    return recipe


# ------------------------------------------------------------------ stages
def _done_file(workdir: Path, stage: str) -> Path:
    return workdir / "stages" / f"{stage}.json"


def _mark_done(workdir: Path, stage: str, report: dict) -> None:
    d = workdir / "stages"
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{stage}.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(_done_file(workdir, stage))


def stage_collect(recipe: Recipe, workdir: Path, progress: bool = True) -> dict:
    from jpg import data

    t0 = time.perf_counter()
    manifest = data.collect(recipe.collect, workdir / "data", progress=progress)
    return {
        "summary": data.summary(workdir / "data"),
        "counts": manifest["counts"],
        "seconds": time.perf_counter() - t0,
    }


def _scene_of(recipe: Recipe):
    from jpg.sim.config import load_scene

    return load_scene(recipe.collect.scene)


def stage_ae(recipe: Recipe, workdir: Path, progress: bool = True) -> dict:
    """Train the autoencoder on the train split; checkpoint every epoch; resume."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from jpg import autoencoder as ae_lib
    from jpg import ckpt, data

    cfg = recipe.ae
    scene = _scene_of(recipe)
    eye = scene.camera.eye_height_m
    train = data.load(workdir / "data", "train", progress=progress)
    val = data.load(workdir / "data", "val")
    n = len(train["label"])
    if n < cfg.batch_size:
        raise ValueError(f"ae: the train split has {n} attempts, fewer than ae.batch_size = {cfg.batch_size}")
    image_shape = train["mask"].shape[1:3]
    model = ae_lib.make_model(cfg, image_shape)
    steps_per_epoch = n // cfg.batch_size
    tx = ae_lib.make_optimizer(cfg, cfg.epochs * steps_per_epoch)
    state = ae_lib.init_state(cfg, model, tx)
    train_dir = workdir / "ckpt" / "ae_train"
    start_epoch, history = 0, []
    if ckpt.latest_step(train_dir) is not None:
        saved = ckpt.restore(train_dir, template={"state": state})
        state = saved["state"]
        meta = ckpt.metadata(train_dir)["user"]
        start_epoch, history = meta["epoch"] + 1, meta["history"]
    step = ae_lib.make_train_step(cfg, model, tx, eye)
    eval_loss = ae_lib.make_eval_loss(cfg, model, eye)
    t0 = time.perf_counter()
    bar = tqdm(
        total=cfg.epochs * steps_per_epoch,
        initial=start_epoch * steps_per_epoch,
        desc="ae: steps",
        disable=not progress,
        unit="step",
    )
    for epoch in range(start_epoch, cfg.epochs):
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        losses = []
        for b in range(steps_per_epoch):
            idx = np.sort(order[b * cfg.batch_size : (b + 1) * cfg.batch_size])
            state, m = step(state, train["rgb"][idx], train["depth"][idx], train["mask"][idx], train["label"][idx])
            losses.append(m["loss"])
            bar.update(1)
        train_loss = float(jnp.mean(jnp.stack(losses)))
        val_loss = _mean_eval(eval_loss, state.params, val, cfg.batch_size) if len(val["label"]) else float("nan")
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        ckpt.save(train_dir, epoch, {"state": state}, {"epoch": epoch, "history": history}, keep=2)
    bar.close()
    meta = {
        "ae": to_dict(cfg),
        "image_shape": list(image_shape),
        "eye_height_m": eye,
        "depth_range_m": [0.0, scene.camera.far_m],
        "history": history,
        "scene": recipe.collect.scene,
    }
    ckpt.save(workdir / "ckpt" / "ae", cfg.epochs, {"params": jax.device_get(state.params)}, meta, keep=1)
    _plot_ae(history, workdir / "figures" / "ae_loss.png")
    return {"epochs": cfg.epochs, "final": history[-1] if history else None, "seconds": time.perf_counter() - t0}


def _mean_eval(eval_loss, params, split: dict, batch: int) -> float:
    tot, cnt = 0.0, 0
    for s in range(0, len(split["label"]), batch):
        sl = slice(s, s + batch)
        loss, _ = eval_loss(params, split["rgb"][sl], split["depth"][sl], split["mask"][sl])
        k = len(split["label"][sl])
        tot += float(loss) * k
        cnt += k
    return tot / max(cnt, 1)


def _plot_ae(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([h["epoch"] + 1 for h in history], [h["train_loss"] for h in history], label="train")
    ax.plot([h["epoch"] + 1 for h in history], [h["val_loss"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("reconstruction loss")
    ax.set_yscale("log")
    ax.set_title("Autoencoder")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def encode_splits(workdir: Path, progress: bool = True, batch: int = 512) -> dict[str, np.ndarray]:
    """Latents and labels of every split with the trained encoder (cached in gsp/latents.npz)."""
    from jpg import autoencoder as ae_lib
    from jpg import data
    from jpg.predictor import load_autoencoder

    cfg, params, meta = load_autoencoder(workdir / "ckpt" / "ae")
    model = ae_lib.make_model(cfg, tuple(meta["image_shape"]))
    encode = ae_lib.make_encode(cfg, model, meta["eye_height_m"])
    out = {}
    for split in ("train", "val", "test"):
        d = data.load(workdir / "data", split)
        zs = [
            np.asarray(encode(params, d["rgb"][s : s + batch], d["depth"][s : s + batch], d["mask"][s : s + batch]))
            for s in range(0, len(d["label"]), batch)
        ]
        out[f"z_{split}"] = np.concatenate(zs) if zs else np.zeros((0, cfg.latent_dim), np.float32)
        out[f"y_{split}"] = d["label"].astype(np.float32)
        out[f"seed_{split}"] = d["seed"]
    return out


def stage_gsp(recipe: Recipe, workdir: Path, progress: bool = True) -> dict:
    """Encode every split, train the GSP on train with early stopping on val, test on test."""
    import jax

    from jpg import ckpt, metrics
    from jpg import gsp as gsp_lib

    t0 = time.perf_counter()
    lat = encode_splits(workdir, progress)
    (workdir / "gsp").mkdir(parents=True, exist_ok=True)
    np.savez_compressed(workdir / "gsp" / "latents.npz", **lat)
    cfg = recipe.gsp
    params, hist = gsp_lib.train(cfg, lat["z_train"], lat["y_train"], lat["z_val"], lat["y_val"], progress=progress)
    predict = gsp_lib.make_predict(gsp_lib.make_model(cfg))
    result = {"sizes": {s: int(len(lat[f"y_{s}"])) for s in ("train", "val", "test")}}
    for split in ("val", "test"):
        if len(lat[f"y_{split}"]):
            result[split] = metrics.summary(lat[f"y_{split}"], predict(params, lat[f"z_{split}"]))
    result["best_epoch"] = hist["best_epoch"]
    ckpt.save(
        workdir / "ckpt" / "gsp",
        hist["best_epoch"] + 1,
        {"params": jax.device_get(params)},
        {"gsp": to_dict(cfg), "metrics": result},
        keep=1,
    )
    (workdir / "gsp" / "metrics.json").write_text(json.dumps({**result, "history": hist}, indent=1))
    (workdir / "figures").mkdir(parents=True, exist_ok=True)
    gsp_lib.plot_curves(hist, workdir / "figures" / "gsp_accuracy.png")
    result["seconds"] = time.perf_counter() - t0
    return result


STAGE_FUNCS = {"collect": stage_collect, "ae": stage_ae, "gsp": stage_gsp}


def run(recipe: Recipe, workdir: Path, stages=STAGES, progress: bool = True, force: bool = False) -> dict:
    """Run ``stages`` in order, skipping finished ones; return each stage's report."""
    workdir.mkdir(parents=True, exist_ok=True)
    recipe_file = workdir / "recipe.json"
    now = to_dict(recipe)

    def same(a: dict, b: dict) -> bool:  # the worker count does not change any result
        strip = lambda d: {**d, "collect": {k: v for k, v in d.get("collect", {}).items() if k != "workers"}}
        return strip(a) == strip(b)

    if recipe_file.is_file() and not same(json.loads(recipe_file.read_text()), now) and not force:
        raise ConfigError(
            f"{workdir} was made by another recipe ({recipe_file}); use a new --workdir, or --force to go on anyway"
        )
    recipe_file.write_text(json.dumps(now, indent=1))
    reports = {}
    for stage in stages:
        done = _done_file(workdir, stage)
        if done.is_file():
            reports[stage] = json.loads(done.read_text())
            print(f"[{stage}] finished earlier, skipped ({done})")
            continue
        print(f"[{stage}] running")
        report = STAGE_FUNCS[stage](recipe, workdir, progress=progress)
        _mark_done(workdir, stage, report)
        reports[stage] = report
        print(f"[{stage}] done: {json.dumps(report)[:300]}")
    return reports


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m jpg.train",
        description=(
            "Train every stage of a recipe (collect grasp data, autoencoder, GSP). Each stage writes under "
            "--workdir; a finished stage is skipped and an interrupted one resumes when you run the command again."
        ),
    )
    parser.add_argument("--recipe", default="train/default.toml", help="recipe TOML (default: train/default.toml)")
    parser.add_argument("--workdir", default=None, help="output folder (default: runs/<recipe name>)")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument(
        "--workers", type=int, default=None, help="collection worker processes (default: the recipe's; 0 = CPU count)"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument("--force", action="store_true", help="go on in a workdir made by another recipe")
    args = parser.parse_args(argv)
    try:
        recipe = load_recipe(args.recipe)
        if args.workers is not None:
            if args.workers < 0:
                raise ConfigError(f"--workers must be 0 (one per CPU) or more, got {args.workers}")
            recipe = replace(recipe, collect=replace(recipe.collect, workers=args.workers))
        stages = [s.strip() for s in args.stages.split(",") if s.strip()]
        bad = [s for s in stages if s not in STAGES]
        if bad:
            raise ConfigError(f"--stages: unknown stage(s) {bad}; expected a subset of {list(STAGES)}")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    workdir = Path(args.workdir) if args.workdir else Path("runs") / recipe.name
    reports = run(recipe, workdir, stages, progress=not args.no_progress, force=args.force)
    if "gsp" in reports and "test" in reports["gsp"]:
        t = reports["gsp"]["test"]
        print(
            f"GSP on the test split ({reports['gsp']['sizes']['test']} attempts): accuracy {t['accuracy']:.3f}, "
            f"F1 {t['f1']:.3f}, AUC {t['auc']:.3f}, ECE {t['ece']:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
