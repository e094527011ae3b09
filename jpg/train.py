"""``python -m jpg.train``: every stage of a recipe, each resumable, outputs under a workdir.

Stages: ``collect`` (labelled grasp attempts), ``ae`` (the autoencoder), ``gsp`` (the
grasp-success predictor), ``sac`` (two push policies: ours, rewarded by the GSP, and the
``sac_no_gsp`` baseline) and ``eval`` (Table I on held-out scenes). A finished stage
leaves ``WORKDIR/stages/<stage>.json`` and is skipped when the command runs again; an
interrupted one continues from what it saved. Changing a recipe section that a finished
stage used is refused (the results would no longer match the recipe); sections of
stages still to run may change.

Workdir::

    data/                 shards + manifest (collect)
    ckpt/ae_train/        autoencoder training state, every epoch (for resuming)
    ckpt/ae/              the trained autoencoder's parameters
    ckpt/gsp/             the trained GSP's parameters; with ckpt/ae: jpg.load_gsp(WORKDIR)
    gsp/latents.npz       the latents and labels of every split (for notebooks)
    gsp/metrics.json      test-split accuracy, F1, AUC, ECE and the training history
    figures/gsp_accuracy.png   the paper's Fig. 3
    ckpt/sac/{ours,sac_no_gsp}/  SAC state, buffer and RNG every few chunks; the last is the policy
    sac/{ours,sac_no_gsp}/episodes.jsonl, summary.json   the training episodes
    figures/sac_reward.png, figures/grasp_success_training.png   the paper's Fig. 4 and Fig. 6
    eval/episodes.jsonl   every evaluation episode (the cache that makes eval resumable)
    eval/results.json     Table I per method with 95% intervals, the seeds, the threshold sweep
    report.md             Table I beside the paper's figures
    figures/filmstrip.png, figures/threshold_sweep.png   the paper's Fig. 5; TCR/APC against tau
    stages/*.json         what each finished stage reported
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from jpg.autoencoder import AEConfig
from jpg.config import ConfigError, from_dict, load_toml, to_dict
from jpg.data import CollectConfig
from jpg.evaluate import EvalConfig
from jpg.gsp import GSPConfig
from jpg.rollout import POLICIES, SACStageConfig

RECIPES_DIR = Path(__file__).resolve().parents[1] / "train"
STAGES = ("collect", "ae", "gsp", "sac", "eval")
SECTIONS = {  # the recipe sections each stage's results depend on
    "collect": ("collect",),
    "ae": ("collect", "ae"),
    "gsp": ("collect", "ae", "gsp"),
    "sac": ("collect", "ae", "gsp", "sac", "sac_no_gsp"),
    "eval": ("collect", "ae", "gsp", "sac", "sac_no_gsp", "eval"),
}
RESULT_FREE_KEYS = {"collect": {"workers"}, "eval": {"workers"}}  # do not change any result


@dataclass(frozen=True)
class Recipe:
    """A training recipe (``train/*.toml``): one section per stage."""

    name: str = "default"
    collect: CollectConfig = field(default_factory=CollectConfig)
    ae: AEConfig = field(default_factory=AEConfig)
    gsp: GSPConfig = field(default_factory=GSPConfig)
    sac: SACStageConfig = field(default_factory=SACStageConfig)
    sac_no_gsp: SACStageConfig = field(
        default_factory=lambda: SACStageConfig(reward="latent", first_seed=2_500_000, tau_threshold=1.01)
    )
    eval: EvalConfig = field(default_factory=EvalConfig)


def recipe_from_dict(d: dict, source: str | None = None) -> Recipe:
    return from_dict(Recipe, d, source=source)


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
    if recipe.sac.reward != "gsp":
        raise ConfigError(f"{path}: 'sac.reward' must be 'gsp' (ours); the baseline is [sac_no_gsp]")
    if recipe.sac_no_gsp.reward != "latent":
        raise ConfigError(f"{path}: 'sac_no_gsp.reward' must be 'latent' (the SAC baseline without the GSP)")
    ev = recipe.eval
    ranges = {
        "collect": (c.first_seed, c.first_seed + c.num_attempts),
        "eval": (ev.first_seed, ev.first_seed + ev.num_scenes),
    }
    for name in POLICIES.values():  # a SAC run uses at most a few scenes per push; checked again in eval
        s = getattr(recipe, name).first_seed
        ranges[name] = (s, s + 1)
    items = sorted(ranges.items(), key=lambda kv: kv[1][0])
    for (a, (lo_a, hi_a)), (b, (lo_b, _)) in zip(items, items[1:]):
        if hi_a > lo_b:
            raise ConfigError(f"{path}: the scene seeds of '{a}' [{lo_a}, {hi_a}) and '{b}' (from {lo_b}) overlap")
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
    from jpg import plots

    fig, ax = plots.subplots(figsize=(6, 4))
    ax.plot([h["epoch"] + 1 for h in history], [h["train_loss"] for h in history], label="train")
    ax.plot([h["epoch"] + 1 for h in history], [h["val_loss"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("reconstruction loss")
    ax.set_yscale("log")
    ax.set_title("Autoencoder")
    ax.grid(alpha=0.3)
    ax.legend()
    plots.save(fig, path)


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


def _latent_norm(workdir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the training split's latents (the policies' input standardisation)."""
    z = np.load(workdir / "gsp" / "latents.npz")["z_train"]
    return z.mean(axis=0).astype(np.float32), (z.std(axis=0) + 1e-3).astype(np.float32)


def _train_policy(args: tuple) -> dict:
    """One SAC run (in its own process when the stage runs both at once)."""
    import jpg
    from jpg import rollout
    from jpg.sim.env import PushGraspEnv

    recipe_dict, workdir, method, progress, position = args
    recipe = recipe_from_dict(recipe_dict)
    workdir = Path(workdir)
    cfg = getattr(recipe, POLICIES[method])
    predictor = jpg.load_gsp(workdir)
    mean, std = _latent_norm(workdir)
    env = PushGraspEnv(recipe.collect.scene)
    try:
        res = rollout.train(
            cfg,
            predictor,
            env,
            workdir / "sac" / method,
            mean,
            std,
            progress=progress,
            ckpt_dir=workdir / "ckpt" / "sac" / method,
            bar_position=position,
        )
    finally:
        env.close()
    return json.loads((workdir / "sac" / method / "summary.json").read_text()) | {"wall_seconds": res.seconds}


def stage_sac(recipe: Recipe, workdir: Path, progress: bool = True) -> dict:
    """Train ours (GSP reward) and the sac_no_gsp baseline; both at once when there are 2+ CPUs."""
    import multiprocessing as mp
    import os

    from jpg import rollout

    t0 = time.perf_counter()
    jobs = [(to_dict(recipe), str(workdir), method, progress, i) for i, method in enumerate(POLICIES)]
    if (os.cpu_count() or 1) >= 2:
        with mp.get_context("spawn").Pool(2) as pool:
            out = pool.map(_train_policy, jobs)
    else:
        out = [_train_policy(j) for j in jobs]
    runs = {m: rollout.read_episodes(workdir / "sac" / m / "episodes.jsonl") for m in POLICIES}
    rollout.plot_curves(
        runs, workdir / "figures" / "sac_reward.png", workdir / "figures" / "grasp_success_training.png"
    )
    return {**dict(zip(POLICIES, out)), "seconds": time.perf_counter() - t0}


def stage_eval(recipe: Recipe, workdir: Path, progress: bool = True) -> dict:
    """Table I on the recipe's evaluation scenes, the threshold sweep, the filmstrip and report.md."""
    from jpg import evaluate

    t0 = time.perf_counter()
    results = evaluate.evaluate(workdir, recipe, progress=progress)
    results["seconds"] = time.perf_counter() - t0
    (workdir / "eval").mkdir(parents=True, exist_ok=True)
    (workdir / "eval" / "results.json").write_text(json.dumps(results, indent=1))
    evaluate.plot_sweep(results, workdir / "figures" / "threshold_sweep.png")
    film = evaluate.filmstrip(workdir, recipe, workdir / "figures" / "filmstrip.png")
    extra = {}
    for name in POLICIES:
        summ = workdir / "sac" / name / "summary.json"
        if summ.exists():
            s = json.loads(summ.read_text())
            extra[f"SAC training ({name})"] = (
                f"{s['env_steps']} pushes over {s['episodes']} episodes ({s['skipped_scenes']} scenes skipped with "
                f"P >= tau at the start), {s['seconds'] / 60:.1f} min; last fifth: return "
                f"{s['mean_return_last_fifth']:.2f}, grasp success {s['grasp_success_last_fifth']:.2f}"
            )
    if film is not None:
        extra["Filmstrip"] = (
            f"evaluation scene {film['seed']}, {film['pushes']} push(es), P {[round(p, 2) for p in film['p']]}"
        )
    gsp_metrics = workdir / "gsp" / "metrics.json"
    if gsp_metrics.exists():
        t = json.loads(gsp_metrics.read_text()).get("test")
        if t:
            extra["GSP on the test split"] = (
                f"accuracy {t['accuracy']:.3f}, F1 {t['f1']:.3f}, AUC {t['auc']:.3f}, ECE {t['ece']:.3f}"
            )
    evaluate.write_report(workdir, results, recipe, extra)
    return {
        "methods": {
            m: {k: v[k] for k in ("gsr", "tcr", "apc", "psr", "episodes")} for m, v in results["methods"].items()
        },
        "seconds": time.perf_counter() - t0,
    }


STAGE_FUNCS = {"collect": stage_collect, "ae": stage_ae, "gsp": stage_gsp, "sac": stage_sac, "eval": stage_eval}


def run(recipe: Recipe, workdir: Path, stages=STAGES, progress: bool = True, force: bool = False) -> dict:
    """Run ``stages`` in order, skipping finished ones; return each stage's report."""
    workdir.mkdir(parents=True, exist_ok=True)
    recipe_file = workdir / "recipe.json"
    now = to_dict(recipe)
    if recipe_file.is_file() and not force:
        before = json.loads(recipe_file.read_text())
        for stage in STAGES:
            if not _done_file(workdir, stage).is_file():
                continue
            for sec in SECTIONS[stage]:
                free = RESULT_FREE_KEYS.get(sec, set())
                a = {k: v for k, v in before.get(sec, {}).items() if k not in free}
                b = {k: v for k, v in now.get(sec, {}).items() if k not in free}
                if sec in before and a != b:
                    raise ConfigError(
                        f"{workdir}: the finished stage '{stage}' used another [{sec}] section ({recipe_file}); "
                        "use a new --workdir, or --force to go on anyway"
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
        description=textwrap.fill(
            "Train and evaluate everything a recipe describes, stage by stage: collect (labelled grasp attempts), "
            "ae (autoencoder), gsp (grasp-success predictor), sac (our GSP-rewarded push policy and the "
            "sac_no_gsp baseline), eval (Table I on held-out scenes: eval/results.json, report.md, figures/). "
            "Each stage writes under --workdir; a finished stage is skipped and an interrupted one resumes "
            "when you run the command again. The run ends by printing Table I."
        ),
        epilog=(
            "recipes: train/smoke.toml (tiny, ~1-2 min), train/default.toml (one 2-core machine),\n"
            "train/paper.toml (the paper's scale). The workdir ends up with:\n"
            + __doc__.split("Workdir::")[1].split('"""')[0].rstrip()
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
    if (workdir / "eval" / "results.json").is_file() and "eval" in reports:
        from jpg import evaluate

        results = json.loads((workdir / "eval" / "results.json").read_text())
        print("\nTable I (this run; 95% intervals) beside the paper's reported figures:\n")
        print(evaluate.table(results))
        print(f"\nreport: {workdir / 'report.md'}")
    elif "gsp" in reports and "test" in reports["gsp"]:
        t = reports["gsp"]["test"]
        print(
            f"GSP on the test split ({reports['gsp']['sizes']['test']} attempts): accuracy {t['accuracy']:.3f}, "
            f"F1 {t['f1']:.3f}, AUC {t['auc']:.3f}, ECE {t['ece']:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
