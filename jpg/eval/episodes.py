"""Evaluation episodes: one loop that knows no method names, the workers that run it, and
the cache of finished episodes.

An episode of a :class:`Run` (a method, and the SAC run it acts with) on a scene seed, at
a tau and with a push budget: reset to the scene, then, while the method's budget lasts
(and for a gated method while P < tau), ask the method's pusher for a point
(:mod:`jpg.eval.methods`) and push there; then grasp, unless a push sent the target out
of the workspace. P is the same GSP for every method.

Episodes run on the ``[run]`` executor's workers (:mod:`jpg.executor`), each with its own
env, predictor and policies (the models are sent by the driver). Every finished episode
is appended to the workdir's ``eval/episodes.jsonl`` at once, so an interrupted evaluation
resumes; a record is reused only for the same run, scene, tau and budget, under the same
method settings and the same models (:func:`provenance`).

tau enters an episode only where it stops: a gated method pushes the same points from the
same scene whatever tau is (nothing it is given depends on it), and stops at the first P
at or above tau. So the episode of one tau *is* the episode of another wherever both stop
at the same push (:func:`serves`): the jobs of one run, scene and budget at several taus
(a sweep) run as one group, highest tau first, and each runs only if no episode made
before it is also its own; a job is also served by a cached episode at another tau. The
record is then the one a run would have written, tau apart, field for field.
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from jpg import ckpt
from jpg import executor as executor_lib
from jpg import policy as policy_lib
from jpg.config import config_hash
from jpg.eval import cases as cases_lib
from jpg.eval import ledger
from jpg.eval import methods as methods_lib
from jpg.executor import Executor
from jpg.predictor import load_gsp
from jpg.progress import bar as progress_bar
from jpg.recipe import Recipe
from jpg.sim.config import load_scene, resolve_scene
from jpg.sim.env import PushGraspEnv
from jpg.workdir import Workdir


@dataclass(frozen=True)
class Run:
    """One column's episodes for one training seed: ``method`` acting with the SAC run
    ``sac_run`` (None: a method without a trained policy, the same run for every seed).
    ``name`` is what the records and the reports call it (``ours``, ``ours-seed7``)."""

    method: str
    name: str
    sac_run: str | None = None


@dataclass(frozen=True)
class Job:
    """One episode to run: ``run`` on scene ``seed``, at ``tau``, with at most ``max_pushes``
    (per grasp, in the retry protocol); with ``case``, on variant ``seed`` of that
    hand-built scene (:mod:`jpg.eval.cases`); with ``actions``, in the retry protocol with
    that budget of actions (:meth:`Worker.episode`)."""

    run: Run
    seed: int
    tau: float
    max_pushes: int
    case: str | None = None
    actions: int | None = None

    def index(self) -> tuple:
        """What a cached record must match besides the settings and the models."""
        return _index(self.run.name, self.seed, self.tau, self.max_pushes, self.case, self.actions)


def _index(
    name: str, seed: int, tau: float, max_pushes: int, case: str | None = None, actions: int | None = None
) -> tuple:
    key = (name, int(seed), f"{tau:.4f}", int(max_pushes))
    if case is not None:
        key = (*key, case, cases_lib.digest(case, seed))
    return key if actions is None else (*key, "retry", int(actions))


def runs_of(recipe: Recipe, method: str) -> list[Run]:
    """A column's runs, one per training seed of the recipe: for a method with a trained
    policy, the run of that policy's k-th SAC run; for the others the same run every time."""
    m = methods_lib.get(method)
    if m.policy is None:
        return [Run(method, method)] * len(recipe.training_seeds)
    return [Run(method, method + s.name[len(m.policy) :], s.name) for s in recipe.sac_runs(m.policy)]


def sweep_taus(recipe: Recipe) -> list[float]:
    """The taus a gated method's validation sweep runs at: ``eval.sweep_taus`` and ``eval.tau_threshold``."""
    return sorted(set(recipe.eval.sweep_taus) | {recipe.eval.tau_threshold})


def sweep_jobs(recipe: Recipe, methods: list[str]) -> list[Job]:
    """The validation sweep's jobs of the gated ``methods``: every run, tau and validation scene,
    each once (a method without a policy has one run for all training seeds)."""
    seeds, taus = recipe.validation_seeds(), sweep_taus(recipe)
    every = (
        Job(r, s, t, recipe.eval.pushes(m)) for m in methods for r in runs_of(recipe, m) for t in taus for s in seeds
    )
    return list(dict.fromkeys(every))


def settings_of(method: str, recipe: Recipe) -> dict:
    """The settings an episode of ``method`` runs with (:attr:`Method.settings`), and for a
    plugin's method the sha256 of the plugin's source (``plugin_sha256``): an edited plugin
    reruns its episodes."""
    m = methods_lib.get(method)
    out = dict(m.settings(recipe.eval))
    if m.plugin is not None:
        out["plugin_sha256"] = methods_lib.plugin_sha256(m.plugin)
    return out


def _json(v):
    return json.loads(json.dumps(v))


class Worker:
    """Everything one worker needs: env, predictor, policies (loaded when first asked for)."""

    def __init__(self, workdir: str | Path, recipe: Recipe):
        self.workdir = Workdir(workdir)
        self.recipe = recipe
        scene = load_scene(recipe.collect.scene)
        budget = max(
            recipe.eval.max_pushes, recipe.eval.gated_max_pushes or 0, *recipe.eval.budgets, recipe.eval.retry_actions
        )
        if budget > scene.max_pushes:  # the gated methods' budgets (eval.gated_max_pushes, budgets) are the eval's own
            scene = replace(scene, max_pushes=budget)
        self.env = PushGraspEnv(scene)
        self.predictor = load_gsp(self.workdir.root)
        self._loaded: dict = {}

    def cached(self, key, make):
        """``make()``, made once per worker under ``key`` (a method's jitted functions: made at
        its first episode, reused by the others)."""
        if key not in self._loaded:
            self._loaded[key] = make()
        return self._loaded[key]

    def policy(self, sac_run: str):
        """``(policy, actor)`` of the SAC run ``sac_run`` (:func:`jpg.policy.load`)."""
        return self.cached(("policy", sac_run), lambda: policy_lib.load(self.workdir.sac(sac_run).policy))

    def greedy(self, sac_run: str):
        """The jitted ``(z, p, mask, depth=None) -> point`` of the SAC run's mean action."""

        def make():
            pol, actor = self.policy(sac_run)
            return pol.greedy(actor)

        return self.cached(("greedy", sac_run), make)

    def context(self, method: methods_lib.Method, sac_run: str | None, seed: int) -> methods_lib.Context:
        """What ``method.start`` is given (:class:`jpg.eval.methods.Context`): the env itself
        only when the method declares it reads simulator state (``privileged``)."""
        return methods_lib.Context(
            seed=seed,
            sac_run=sac_run,
            eval=self.recipe.eval,
            scene=self.env.cfg,
            greedy=self.greedy,
            policy=self.policy,
            cached=self.cached,
            sim=self.env if method.privileged else methods_lib.SealedSim(method.name),
        )

    def episode(
        self,
        run: Run,
        seed: int,
        tau: float,
        max_pushes: int,
        frames: bool = False,
        case: str | None = None,
        actions: int | None = None,
    ) -> dict:
        """One episode's record (the module docstring); ``frames``: also the observations
        before each push and around the grasp (the filmstrip); ``case``: on variant ``seed``
        of that hand-built scene; ``actions``: the retry protocol (:func:`retry_record`)."""
        if actions is not None:
            return self._retry_episode(run, seed, tau, max_pushes, case, actions)
        method = methods_lib.get(run.method)
        env, pred = self.env, self.predictor
        env.rebuild()  # the episode is the same whatever this worker ran before
        obs, info = env.reset(seed=seed, options=None if case is None else cases_lib.scene(case, seed))
        visible = env.target_visibility(obs["mask"])
        z, p = pred.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        ps, points, shots, extras = [p], [], [], {}
        in_ws = True
        n_push = max_pushes if method.pushes else 0
        push = method.start(self.context(method, run.sac_run, seed)) if n_push else None
        while len(points) < n_push and not (method.gated and p >= tau):
            if frames:
                shots.append({"obs": obs["rgb"].copy(), "mask": obs["mask"].copy(), "p": p, "what": "push"})
            obs, info, z, p = self._push(run, seed, push, obs, info, z, p, points, ps, extras)
            if not info["target_in_workspace"]:
                in_ws = False
                break
        success = False
        if in_ws:
            if frames:
                shots.append({"obs": obs["rgb"].copy(), "mask": obs["mask"].copy(), "p": p, "what": "grasp"})
            after, _, _, _, ginfo = env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
            success = bool(ginfo["grasp_success"])
            if frames:
                what = "after the grasp:\ntarget lifted" if success else "after the grasp:\nmissed"
                shots.append({"obs": after["rgb"].copy(), "mask": None, "p": math.nan, "what": what})
        rec = {
            "method": run.name,
            "seed": seed,
            "tau": tau,
            "pushes": len(points),
            "p": ps,
            "points": points,
            "grasped": in_ws,
            "grasp_success": success,
            "out_of_workspace": not in_ws,
            "visible": visible,  # the target's visible share at the start
        }
        if extras:  # under their own key: an extra named like a field of the record changes nothing
            rec["extras"] = extras
        if frames:
            rec["frames"] = shots
        return rec

    def _push(self, run: Run, seed: int, push, obs, info, z, p, points: list, ps: list, extras: dict) -> tuple:
        """One push where the method's ``push`` says: its point and extras recorded, and the
        new ``(obs, info, z, p)``, P appended to ``ps``."""
        a, extra = push(obs, info, z, p)
        for k, v in extra.items():
            extras.setdefault(k, []).append(v)
        obs, _, _, _, info = self.env.step({"primitive": 0, "point": a})
        if info.get("push_refused"):  # recipe.check bounds max_pushes by the scene's; this is a bug
            raise RuntimeError(f"the env refused push {len(points) + 1} of {run.name} on scene {seed}")
        points.append(np.asarray(a).tolist())
        z, p = self.predictor.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        ps.append(p)
        return obs, info, z, p

    def _retry_episode(self, run: Run, seed: int, tau: float, max_pushes: int, case: str | None, actions: int) -> dict:
        """The retry protocol of Xu et al. 2021 and VFT: the method's one-grasp episode (push
        while its budget lasts, and for a gated method while P < tau; then grasp), and after
        a missed grasp the same again from the scene the gripper left, until the target is
        lifted or leaves the workspace, or ``actions`` actions (pushes and grasps both
        count) are spent. The last action of the budget is always a grasp."""
        method = methods_lib.get(run.method)
        env, pred = self.env, self.predictor
        env.rebuild()
        options = {"retry_grasps": True} if case is None else {**cases_lib.scene(case, seed), "retry_grasps": True}
        obs, info = env.reset(seed=seed, options=options)
        z, p = pred.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        kinds, ps, points, grasps, extras = [], [p], [], [], {}
        push = method.start(self.context(method, run.sac_run, seed)) if method.pushes and max_pushes else None
        lifted, in_ws = False, True
        while len(kinds) < actions:
            cycle = min(max_pushes if push is not None else 0, actions - len(kinds) - 1)
            for _ in range(cycle):
                if method.gated and p >= tau:
                    break
                obs, info, z, p = self._push(run, seed, push, obs, info, z, p, points, ps, extras)
                kinds.append("push")
                if not info["target_in_workspace"]:
                    in_ws = False
                    break
            if not in_ws:
                break
            obs, _, terminated, _, info = env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
            kinds.append("grasp")
            grasps.append(bool(info["grasp_success"]))
            lifted = grasps[-1]
            if lifted:
                break
            if terminated or not info["target_in_workspace"]:  # a missed grasp that dropped it outside
                in_ws = False
                break
            z, p = pred.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
            ps.append(p)
        return {
            "method": run.name,
            "seed": seed,
            "tau": tau,
            "protocol": "retry",
            "actions": len(kinds),
            "kinds": kinds,
            "pushes": len(points),
            "p": ps,  # P before the first action and after each action but a lifting grasp
            "points": points,
            "grasps": grasps,
            "grasp_success": lifted,  # the task: the target lifted within the budget
            "out_of_workspace": not in_ws,
            **({"extras": extras} if extras else {}),
        }

    def close(self):
        self.env.close()


_WORKER: Worker | None = None
_WORKER_DIR = None


def _init_worker(files: dict[str, bytes], recipe: Recipe, plugins: tuple[str, ...] = ()) -> None:
    """A worker's :class:`Worker`, on the trained models the driver sent (``executor.pack``),
    with the plugins whose methods it may run."""
    global _WORKER, _WORKER_DIR
    for spec in plugins:
        methods_lib.load_plugin(spec)
    _WORKER_DIR = tempfile.TemporaryDirectory(prefix="jpg-eval-")
    _WORKER = Worker(executor_lib.unpack(files, _WORKER_DIR.name), recipe)


def _job(job: Job) -> dict:
    rec = _WORKER.episode(job.run, job.seed, job.tau, job.max_pushes, case=job.case, actions=job.actions)
    rec["max_pushes"] = job.max_pushes
    rec["settings"] = settings_of(job.run.method, _WORKER.recipe)  # under their own key, as extras are
    return rec


def serves(rec: dict, job: Job) -> bool:
    """Whether the one-grasp record ``rec`` of ``job``'s run, scene and budget (at any tau) is
    also ``job``'s episode: always for a method that is not gated or does not push; for a
    gated one when P stayed below ``job.tau`` before the push it stopped at, and there P
    reached it, or the budget was spent, or the target left the workspace."""
    method = methods_lib.get(job.run.method)
    if job.actions is not None or rec.get("protocol") == "retry":
        return False
    if not (method.gated and method.pushes and job.max_pushes):
        return True
    p, k = rec["p"], rec["pushes"]
    if any(x >= job.tau for x in p[:k]):
        return False
    return p[k] >= job.tau or k == job.max_pushes or bool(rec["out_of_workspace"])


def _trajectory(job: Job):
    """What the jobs of one group share (all but tau); a retry job is a group of its own."""
    return (job.run, job.seed, job.max_pushes, job.case) if job.actions is None else job


def _groups(jobs: list[Job]) -> list[tuple[Job, ...]]:
    """``jobs`` by :func:`_trajectory`, each group highest tau first, in order of first appearance."""
    out: dict = {}
    for j in jobs:
        out.setdefault(_trajectory(j), []).append(j)
    return [tuple(sorted(g, key=lambda j: -j.tau)) for g in out.values()]


def _group_job(group: tuple[Job, ...]) -> list[dict]:
    """The records of one group's jobs (highest tau first): each the first record made for
    the group that :func:`serves` it, tau set to its own, else its own episode, run."""
    made, out = [], []
    for job in group:
        src = next((r for r in made if serves(r, job)), None)
        if src is None:
            src = _job(job)
            made.append(src)
        out.append(_at(src, job.tau))
    return out


def _at(rec: dict, tau: float) -> dict:
    """A copy of ``rec`` (nothing shared) with its tau set: the record a run at ``tau`` writes."""
    out = copy.deepcopy(rec)
    out["tau"] = tau
    return out


def provenance(workdir: Path, recipe: Recipe, runs) -> dict[str, dict]:
    """``{run name: {"ae", "gsp", "scene", "policy"}}``: the sha256 of each checkpoint payload
    an episode of the run acts with (the policy's: None for a method without one) and the
    scene's hash. Part of every cached episode's match: after retraining in place, or in a
    copied workdir, old episodes match no job and run again."""
    wd = Workdir(workdir)
    base = {
        "ae": ckpt.metadata(wd.ae)["sha256"],
        "gsp": ckpt.metadata(wd.gsp)["sha256"],
        "scene": config_hash(load_scene(recipe.collect.scene)),
    }
    policies: dict[str, str | None] = {}
    out = {}
    for run in runs:
        if run.sac_run is not None and run.sac_run not in policies:
            folder = wd.sac(run.sac_run).policy
            policies[run.sac_run] = ckpt.metadata(folder)["sha256"] if ckpt.latest_step(folder) is not None else None
        out[run.name] = {**base, "policy": policies.get(run.sac_run)}
    return out


def absolute_scene(recipe: Recipe) -> Recipe:
    """``recipe`` with its scene file resolved here, at the driver (a path relative to this
    folder would name nothing in a worker that runs in another one)."""
    return replace(recipe, collect=replace(recipe.collect, scene=str(resolve_scene(recipe.collect.scene))))


def _matches(rec: dict, settings: dict, prov: dict) -> bool:
    """Whether a cached record ran under ``settings`` (as JSON keeps them) with the models ``prov``
    (a record written before settings had their own key holds them among its fields)."""
    stored = rec.get("settings") if isinstance(rec.get("settings"), dict) else rec
    return rec.get("provenance") == prov and all(stored.get(k) == v for k, v in settings.items())


def read_cache(path: Path) -> dict[tuple, list[dict]]:
    """The cached records by :meth:`Job.index` (a line cut by a crash is skipped: that
    episode runs again)."""
    out: dict[tuple, list[dict]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
                index = _index(
                    rec["method"], rec["seed"], rec["tau"], rec["max_pushes"], rec.get("case"), rec.get("retry_actions")
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                continue
            out.setdefault(index, []).append(rec)
    return out


@dataclass
class Plan:
    """What :func:`run_jobs` finds for ``jobs`` before running any: ``done`` (each job's cached
    record, or one served by a cached episode at another tau, already written to the cache),
    ``todo`` (the rest, in :func:`_groups`), and what a record written for them carries."""

    cache: Path
    done: dict
    todo: list
    prov: dict

    def groups(self) -> list[tuple[Job, ...]]:
        return _groups(self.todo)

    def write(self, f, group: tuple[Job, ...], recs: list[dict]) -> None:
        """The records a worker made for ``group`` (:func:`_group_job`), into the open cache
        ``f`` and ``done``."""
        for job, rec in zip(group, recs):
            rec["provenance"] = self.prov[job.run.name]
            if job.case is not None:  # what the cache is read by (Job.index)
                rec["case"] = job.case
            if job.actions is not None:
                rec["retry_actions"] = job.actions
            f.write(json.dumps(rec) + "\n")
            self.done[job] = rec
        f.flush()


def plan(workdir: Path, recipe: Recipe, jobs: list[Job]) -> Plan:
    """The jobs' cached records and those still to run (:class:`Plan`); a job served by a
    cached episode at another tau gets its record written to the cache here."""
    wd = Workdir(workdir)
    cache_path = wd.eval_episodes
    cache_path.parent.mkdir(parents=True, exist_ok=True)
    cached = read_cache(cache_path)
    prov = provenance(wd.root, recipe, dict.fromkeys(j.run for j in jobs))
    settings = {m: _json(settings_of(m, recipe)) for m in {j.run.method for j in jobs}}
    done: dict[Job, dict] = {}
    for j in jobs:
        hit = [r for r in cached.get(j.index(), ()) if _matches(r, settings[j.run.method], prov[j.run.name])]
        if hit:
            done[j] = hit[-1]
    todo = list(dict.fromkeys(j for j in jobs if j not in done))
    # a cached episode at another tau that is also a job's (serves) is its record, written as a run's would be
    by_trajectory: dict = {}
    for recs in cached.values():
        for r in recs:
            if r.get("protocol") != "retry" and "retry_actions" not in r:
                by_trajectory.setdefault((r["method"], r["seed"], r["max_pushes"], r.get("case")), []).append(r)
    served = {}
    for j in todo:
        pool = by_trajectory.get((j.run.name, j.seed, j.max_pushes, j.case), ()) if j.actions is None else ()
        src = next((r for r in pool if _matches(r, settings[j.run.method], prov[j.run.name]) and serves(r, j)), None)
        if src is not None:
            served[j] = _at(src, j.tau)
    if served:
        with open(cache_path, "a") as f:
            f.writelines(json.dumps(rec) + "\n" for rec in served.values())
        done |= served
    return Plan(cache_path, done, [j for j in todo if j not in served], prov)


def worker_args(workdir: Path, recipe: Recipe, policies: bool = True) -> tuple:
    """The arguments of a worker's initializer (:func:`_init_worker`): the models it acts with
    (the trained policies too with ``policies``), the recipe and the plugins."""
    wd = Workdir(workdir)
    models = executor_lib.pack(wd.root, [wd.ae, wd.gsp])  # every method needs them
    if policies:
        models |= executor_lib.pack(wd.root, [wd.policies], missing_ok=True)  # the methods that push by a policy
    return models, absolute_scene(recipe), methods_lib.plugins()


def run_jobs(
    workdir: Path, recipe: Recipe, jobs: list[Job], progress: bool = True, executor: Executor | None = None
) -> dict[Job, dict]:
    """Run episode jobs on the executor's workers (default: one made from the recipe's
    ``[run]``), each finished episode appended to the cache at once; returns every job's
    record, cached or new. Jobs on the recipe's test scenes are refused outside an open
    :func:`jpg.eval.ledger.test_look`, which records the look in the test ledger."""
    lo, hi = recipe.seeds.test
    test = [j for j in jobs if j.case is None and lo <= j.seed <= hi]
    if test:
        ledger.check_open(workdir, f"{len(test)} of these jobs' scenes (scene {test[0].seed}, ...)")
    planned = plan(workdir, recipe, jobs)
    bar = progress_bar(
        total=len(jobs), initial=len(jobs) - len(planned.todo), desc="eval: episodes", unit="ep", progress=progress
    )
    if planned.todo:
        own = executor is None
        executor = Executor(recipe.run) if own else executor
        try:
            groups = planned.groups()  # one job per group but for a sweep's taus
            with open(planned.cache, "a") as f:
                for group, recs in zip(
                    groups, executor.map(_group_job, groups, _init_worker, worker_args(workdir, recipe))
                ):
                    planned.write(f, group, recs)
                    bar.update(len(group))
        finally:
            if own:
                executor.close()
    bar.close()
    return {j: planned.done[j] for j in jobs}
