"""The stages of ``python -m jpg.train`` (:mod:`jpg.train` runs them in order), and what
keeps a workdir honest between runs: the clock that adds up a resumed stage's processes,
the code version a stage records, and the guard that refuses a recipe whose sections
differ from those a stage used.

``collect`` (labelled grasp attempts, :mod:`jpg.data`), ``ae`` (the autoencoder),
``gsp`` (the grasp-success predictor and its calibration), ``sac`` (every SAC run of
both push policies, in parallel) and ``eval`` (Table I, :mod:`jpg.eval.protocol`, and
the report). Each is ``stage_<name>(recipe, workdir, progress, executor) -> report``.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import numpy as np

from jpg import autoencoder as ae_lib
from jpg import calibration, ckpt, data, metrics, rollout
from jpg import executor as executor_lib
from jpg import files as files_lib
from jpg import gsp as gsp_lib
from jpg.config import ConfigError, read_json, to_dict
from jpg.eval import prefetch, protocol
from jpg.eval import report as eval_report
from jpg.executor import Executor
from jpg.predictor import load_autoencoder, load_gsp
from jpg.progress import bar as progress_bar
from jpg.recipe import Recipe, from_stored
from jpg.sim.config import load_scene, resolve_scene
from jpg.sim.env import PushGraspEnv
from jpg.workdir import Workdir

STAGES = ("collect", "ae", "gsp", "sac", "eval")
SECTIONS = {  # the recipe sections (or "section.key") each stage's results depend on
    "collect": ("seeds.train", "collect"),
    "ae": ("seeds.train", "collect", "ae"),
    "gsp": ("seeds.train", "collect", "ae", "gsp"),
    "sac": ("seeds.train", "collect", "ae", "gsp", "training_seeds", "sac", "sac_no_gsp"),
    "eval": ("collect", "ae", "gsp", "training_seeds", "sac", "sac_no_gsp", "seeds", "eval"),
}
RESULT_FREE_SECTIONS = {"run"}  # where the work runs changes no result


# ------------------------------------------------------------------ stages
def stage_collect(recipe: Recipe, workdir: Path, progress: bool = True, executor: Executor | None = None) -> dict:
    wd = Workdir(workdir)
    t0 = time.perf_counter()
    with _executor(recipe, executor) as ex:
        manifest = data.collect(recipe.collect, wd.data, progress=progress, executor=ex)
    return {"summary": data.summary(wd.data), "counts": manifest["counts"], "seconds": time.perf_counter() - t0}


def stage_ae(recipe: Recipe, workdir: Path, progress: bool = True, executor: Executor | None = None) -> dict:
    """Train the autoencoder on the train split (:func:`jpg.autoencoder.train`; resumable)."""
    wd = Workdir(workdir)
    cfg = recipe.ae
    camera = load_scene(recipe.collect.scene).camera
    t0 = time.perf_counter()
    train_split = data.load(wd.data, "train", progress=progress)
    val_split = data.load(wd.data, "val")
    params, history = ae_lib.train(cfg, train_split, val_split, camera.eye_height_m, wd.ae_train, progress)
    meta = {
        "ae": to_dict(cfg),
        "image_shape": list(train_split["mask"].shape[1:3]),
        "eye_height_m": camera.eye_height_m,
        "depth_range_m": [0.0, camera.far_m],
        "history": history,
        "scene": recipe.collect.scene,
    }
    ckpt.save(wd.ae, cfg.epochs, {"params": params}, meta, keep=1)
    ae_lib.plot_loss(history, wd.figure("ae_loss"))
    return {"epochs": cfg.epochs, "final": history[-1] if history else None, "seconds": time.perf_counter() - t0}


def encode_splits(workdir: Path, progress: bool = True, batch: int = 512) -> dict[str, np.ndarray]:
    """Latents and labels of every split of the run's data set with its trained encoder
    (:func:`encode_data`; computed afresh, not cached), with a progress bar over the batches."""
    wd = Workdir(workdir)
    return encode_data(wd.ae, wd.data, batch, progress)


def encode_data(ae_dir: Path, data_dir: Path, batch: int = 512, progress: bool = False) -> dict[str, np.ndarray]:
    """``{z_<split>, y_<split>, seed_<split>, policy_<split>}`` for every split of the data set
    ``data_dir``, encoded by the autoencoder of ``ae_dir`` in batches of ``batch``."""
    cfg, params, meta = load_autoencoder(ae_dir)
    model = ae_lib.make_model(cfg, tuple(meta["image_shape"]))
    encode = ae_lib.make_encode(cfg, model, meta["eye_height_m"])
    out = {}
    for split in ("train", "val", "test"):  # one split in memory at a time
        d = data.load(data_dir, split)
        zs = []
        with progress_bar(total=len(d["label"]), desc=f"gsp: encode {split}", unit="obs", progress=progress) as bar:
            for s in range(0, len(d["label"]), batch):
                zs.append(np.asarray(encode(params, *(d[k][s : s + batch] for k in ("rgb", "depth", "mask")))))
                bar.update(len(zs[-1]))
        out[f"z_{split}"] = np.concatenate(zs) if zs else np.zeros((0, cfg.latent_dim), np.float32)
        out[f"y_{split}"] = d["label"].astype(np.float32)
        out[f"seed_{split}"] = d["seed"]
        out[f"policy_{split}"] = d["policy"]
    return out


def stage_gsp(recipe: Recipe, workdir: Path, progress: bool = True, executor: Executor | None = None) -> dict:
    """Encode every split, train the GSP on train with early stopping on val, test on test."""
    wd = Workdir(workdir)
    t0 = time.perf_counter()
    lat = encode_splits(workdir, progress)
    wd.latents.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(wd.latents, **lat)
    mean, std = latent_norm_of(lat["z_train"])
    np.savez(wd.latent_norm, mean=mean, std=std)
    cfg = recipe.gsp
    params, hist = gsp_lib.train(cfg, lat["z_train"], lat["y_train"], lat["z_val"], lat["y_val"], progress=progress)
    logits = gsp_lib.make_logits(gsp_lib.make_model(cfg))
    cal = calibration.fit(cfg.calibration, np.asarray(logits(params, lat["z_val"])), lat["y_val"])  # validation only
    result = {"sizes": {s: int(len(lat[f"y_{s}"])) for s in ("train", "val", "test")}}
    for split in ("val", "test"):  # the metrics of the calibrated P (AUC is the same before and after)
        y = lat[f"y_{split}"]
        if len(y):
            p = calibration.apply(cal, logits(params, lat[f"z_{split}"]))
            result[split] = metrics.summary(y, p)
            by_policy = lat[f"policy_{split}"].astype(bool)
            if by_policy.any():  # a second round's attempts pushed by the earlier policy, on their own
                result[f"{split}_by_policy"] = metrics.summary(y[by_policy], np.asarray(p)[by_policy])
    result["best_epoch"] = hist["best_epoch"]
    if len(lat["y_test"]):
        y, raw = lat["y_test"], logits(params, lat["z_test"])
        before, after = calibration.apply(None, raw), calibration.apply(cal, raw)
        result["calibration"] = {
            **cal,
            "ece_before": float(metrics.expected_calibration_error(y, before)),
            "ece_after": float(metrics.expected_calibration_error(y, after)),
            "split": "test (fitted on val)",
        }
        title = f"GSP on the test split ({len(y)} attempts)\n{cfg.calibration} calibration, fitted on validation"
        gsp_lib.plot_reliability(y, before, after, wd.figure("gsp_reliability"), title)
    meta = {"gsp": to_dict(cfg), "metrics": result, "calibration": cal}
    ckpt.save(wd.gsp, hist["best_epoch"] + 1, {"params": jax.device_get(params)}, meta, keep=1)
    files_lib.write_json(wd.gsp_metrics, {**result, "history": hist})
    gsp_lib.plot_curves(hist, wd.figure("gsp_accuracy"))
    result["seconds"] = time.perf_counter() - t0
    return result


def latent_norm_of(z_train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (+ 1e-3) of the training split's latents: the policies' input standardisation."""
    return z_train.mean(axis=0).astype(np.float32), (z_train.std(axis=0) + 1e-3).astype(np.float32)


def _latent_norm(wd: Workdir) -> tuple[np.ndarray, np.ndarray]:
    """The policies' input standardisation: the small ``gsp/latent_norm.npz`` that the gsp
    stage writes beside the latents (all a workdir carried without the latents needs), or, in
    a workdir made before the gsp stage wrote it, computed from ``gsp/latents.npz``."""
    if wd.latent_norm.is_file():
        with np.load(wd.latent_norm) as f:
            return f["mean"], f["std"]
    if wd.latents.is_file():
        return latent_norm_of(np.load(wd.latents)["z_train"])
    raise FileNotFoundError(
        f"{wd.root}: neither {wd.latents.name} nor {wd.latent_norm.name} in {wd.latents.parent}: "
        "the gsp stage writes them; run it first (--stages gsp)"
    )


def _train_policy(job: tuple) -> dict:
    """One SAC run, in a worker process: in the workdir itself when the worker shares the
    driver's filesystem, else in a temporary folder whose files go back to the driver."""
    scene, cfg, name, workdir, files, mean, std, progress, position = job
    with tempfile.TemporaryDirectory(prefix="jpg-sac-") as tmp:
        wd = Workdir(workdir if workdir is not None else executor_lib.unpack(files, tmp))
        run = wd.sac(name)
        env = PushGraspEnv(scene)
        try:
            res = rollout.train(cfg, load_gsp(wd.root), env, run, mean, std, progress=progress, bar_position=position)
        finally:
            env.close()
        out = {"summary": json.loads(run.summary.read_text()) | {"wall_seconds": res.seconds}}
        if workdir is None:
            out["files"] = executor_lib.pack(wd.root, _sac_folders(wd, name), missing_ok=True)
        return out


def _sac_folders(wd: Workdir, name: str) -> list[Path]:
    run = wd.sac(name)
    return [p.relative_to(wd.root) for p in (run.root, run.ckpt, run.policy)]


def stage_sac(recipe: Recipe, workdir: Path, progress: bool = True, executor: Executor | None = None) -> dict:
    """Train ours (GSP reward) and the sac_no_gsp baseline, once per training seed, in parallel
    on the executor's workers. On a local executor a worker with no run left to take runs
    the eval stage's validation sweeps of the methods without a policy meanwhile, into the
    eval cache (:mod:`jpg.eval.prefetch`; how many records: ``eval_records_beside``)."""
    wd = Workdir(workdir)
    t0 = time.perf_counter()
    mean, std = _latent_norm(wd)
    specs = recipe.sac_runs()
    with _executor(recipe, executor) as ex:
        shared = ex.shares_filesystem
        jobs = []
        for i, run in enumerate(specs):
            files = None
            if not shared:  # the models, and what an interrupted run of this policy saved
                files = executor_lib.pack(wd.root, [wd.ae, wd.gsp])
                files |= executor_lib.pack(wd.root, _sac_folders(wd, run.name), missing_ok=True)
            local_bar = progress and ex.kind == "local"
            where = str(wd.root) if shared else None
            jobs.append(
                (str(resolve_scene(recipe.collect.scene)), run.cfg, run.name, where, files, mean, std, local_bar, i)
            )
        out = {}
        # on a local pool, a worker with no run left to take runs the eval's policy-free sweeps meanwhile
        results, beside = prefetch.beside(ex, _train_policy, jobs, wd.root, recipe)
        bar = progress_bar(total=len(jobs), desc="sac: runs", unit="run", progress=progress and ex.kind != "local")
        for run, res in zip(specs, results):
            if "files" in res:
                executor_lib.unpack(res["files"], wd.root)
            out[run.name] = res["summary"]
            bar.update(1)
        bar.close()
    runs = {r.name: rollout.read_episodes(wd.sac(r.name).episodes) for r in specs}
    rollout.plot_curves(runs, wd.figure("sac_reward"), wd.figure("grasp_success_training"))
    return {**out, "eval_records_beside": beside, "seconds": time.perf_counter() - t0}


def _executor(recipe: Recipe, executor: Executor | None):
    """The run's executor, or (when a stage runs on its own) one made from ``[run]``."""
    return contextlib.nullcontext(executor) if executor is not None else Executor(recipe.run)


def stage_eval(recipe: Recipe, workdir: Path, progress: bool = True, executor: Executor | None = None) -> dict:
    """Table I on the recipe's evaluation scenes (jpg.eval.protocol), results.json and report.md."""
    wd, t0 = Workdir(workdir), time.perf_counter()
    with _executor(recipe, executor) as ex:
        results = protocol.evaluate(workdir, recipe, progress=progress, executor=ex)
    cal = json.loads(wd.gsp_metrics.read_text()).get("calibration", {}) if wd.gsp_metrics.exists() else {}
    results.calibration = {k: cal.get(k) for k in ("method", "ece_before", "ece_after")}
    results.seconds = time.perf_counter() - t0
    data = results.to_json()  # standard JSON: an undefined figure is null
    files_lib.write_json(wd.results, data)
    eval_report.render(workdir, recipe, {**data, "filmstrip": results.filmstrip})  # with its frames
    return {"methods": results.summary(), "seconds": time.perf_counter() - t0}


STAGE_FUNCS = {"collect": stage_collect, "ae": stage_ae, "gsp": stage_gsp, "sac": stage_sac, "eval": stage_eval}


def _part(recipe: dict, name: str):
    """A section (``"ae"``) or one key of it (``"seeds.train"``) of a recipe dict; None if absent."""
    sec, _, key = name.partition(".")
    value = recipe.get(sec)
    return value.get(key) if key and isinstance(value, dict) else value


def code_version() -> str:
    """The first 16 hex digits of a sha256 over the package's Python sources (``jpg/``, by
    relative path and content): which code a stage ran, whether or not it is a git checkout."""
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


class StageClock:
    """A stage's wall time over every process that worked on it (a resumed stage's own
    ``seconds`` count its last process only): the total so far is rewritten to ``path``
    every ``every`` seconds from a daemon thread, so a killed process loses at most that.

    It also keeps the :func:`code_version` of every process (``codes``, in order, each once):
    a stage resumed with other code says so on stderr, since its results then mix both.
    """

    def __init__(self, path: Path, every: float = 30.0, code: str | None = None):
        self.path, self.every = path, every
        before = json.loads(path.read_text()) if path.is_file() else {}
        self.before = float(before.get("wall_seconds", 0.0))
        self.processes = int(before.get("processes", 0)) + 1
        code = code or code_version()
        self.codes = list(before.get("codes", []))
        if self.codes and self.codes[-1] != code:
            print(
                f"warning: {path.name.split('.')[0]} resumes with other code (jpg sources {code}, "
                f"before {', '.join(self.codes)}): its results will mix both",
                file=sys.stderr,
            )
        if code not in self.codes:
            self.codes.append(code)
        self._t0 = time.perf_counter()
        self._end: float | None = None  # set when the stage's work ends
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True)

    def total(self) -> float:
        """Seconds over every process so far (up to the end of this one's work, once ended)."""
        return self.before + (self._end if self._end is not None else time.perf_counter()) - self._t0

    def _save(self) -> None:
        files_lib.write_json(
            self.path, {"wall_seconds": self.total(), "processes": self.processes, "codes": self.codes}
        )

    def _tick(self) -> None:
        while not self._stop.wait(self.every):
            self._save()

    def __enter__(self) -> StageClock:
        self._save()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._end = time.perf_counter()
        self._stop.set()
        self._thread.join()
        self._save()


def _stage_recipe(wd: Workdir, stage: str) -> tuple[dict | None, Path]:
    """The recipe a stage ran with, from its own record: ``stages/<stage>.json`` when it
    finished, ``stages/<stage>.started.json`` while unfinished (older runs: ``recipe.json``
    for a finished stage; None for an unfinished one)."""
    done, started = wd.stage_done(stage), wd.stage_started(stage)
    if done.is_file():
        rec = read_json(done, f"the report of stage {stage}")
        if isinstance(rec, dict) and isinstance(rec.get("recipe"), dict):
            return rec["recipe"], done
        return (read_json(wd.recipe, "the run's recipe") if wd.recipe.is_file() else None), wd.recipe
    if started.is_file():
        rec = read_json(started, f"the start record of stage {stage}")
        return (rec.get("recipe") if isinstance(rec, dict) else None), started
    return None, started


def _check_unchanged(wd: Workdir, now: dict) -> None:
    """Refuse a recipe whose sections differ from those a stage used: a finished one (its
    results would describe another recipe) or one started and unfinished (its saved state,
    resumed, would mix two recipes).

    Only what a stage's results depend on counts (:data:`SECTIONS`): moving the test block
    after collection, say, leaves the finished collection valid. Each stage keeps the recipe
    it ran with in its own record, so rewriting ``recipe.json`` (``--force``) erases nothing.
    """
    for stage in STAGES:
        raw, source = _stage_recipe(wd, stage)
        if raw is None:
            continue
        # through the dataclasses: a key added to the code since (with the default that keeps
        # what the run did) is filled in, not taken for a change
        before = to_dict(from_stored(raw, source=str(source)))
        state = "finished" if wd.stage_done(stage).is_file() else "unfinished"
        for sec in SECTIONS[stage]:
            top = sec.partition(".")[0]
            if top in RESULT_FREE_SECTIONS or top not in before:
                continue
            if _part(before, sec) != _part(now, sec):
                raise ConfigError(
                    f"{wd.root}: the {state} stage '{stage}' used another [{sec}] section ({source}); "
                    "use a new --workdir, or --force to go on anyway"
                )
