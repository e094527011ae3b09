"""Table I: every method on the same held-out scenes (paper IV), with tau chosen on others.

The protocol (:class:`jpg.recipe.SeedBlocks`): tau is chosen on the validation scenes (a
sweep of ``ours`` over ``eval.sweep_taus``, the rule ``eval.tau_rule``); then every
method runs once on the test scenes with that tau. Methods (each episode starts from
``env.reset(seed=s)``, the same seeds for every method):

* ``ours``: while P < tau and fewer than ``eval.gated_max_pushes`` pushes (unset:
  ``eval.max_pushes``; the same budget for every gated method), push with the SAC
  policy's mean action; then grasp.
* ``ours_critic`` (a variant a recipe may add to ``eval.methods``): ours' stop, pushing
  at the best of ``eval.critic_candidates`` actions sampled from its actor, scored by its
  critic (:meth:`jpg.policy.Policy.best_of`).
* ``ours_resample`` (a variant a recipe may add): ours, except that after a push that
  moved P by less than :data:`STILL_P` the next push is a sample of the policy's Gaussian
  (a key from the scene seed and the push's index) instead of its mean. The mean action is
  a function of the view, so after a push that changed nothing it repeats that push.
* ``ours_contact`` (a variant a recipe may add): ours, except that a mean action whose push
  would sweep empty floor as far as the depth image shows (:func:`push_touches`) gives way
  to the first of ``eval.contact_candidates`` samples of the policy that meets something
  (a key from the scene seed and the push's index; none: the mean). The record's
  ``contact`` lists each push's choice: 0 the mean, i the i-th sample, -1 none met anything.
* ``ours_or_heuristic`` (a variant a recipe may add): ours' stop, pushing at its mean
  action or at the height heuristic's point, whichever its critic values more
  (:meth:`jpg.policy.Policy.judge`; ties to the mean). The record's ``heuristic`` lists
  each push's choice (true: the heuristic's point).
* ``heuristic_gsp``, ``random_gsp`` (ablations, gated exactly like ours): the height
  heuristic's push point, or a uniform random one, while P < tau; then grasp. Ours
  against them tells the learnt push point from the gate.
* ``heuristic``: the paper's height baseline: push at the highest point of the depth
  image inside the push box around the target (the target's own pixels excluded, since
  the point is to clear what stands around it), ``eval.max_pushes`` pushes (the paper's
  five), then grasp.
* ``sac_no_gsp``: the SAC trained without the predictor (latent-change + grasp reward),
  mean action, ``eval.max_pushes`` pushes, then grasp.
* ``direct``: grasp at once.

An episode also ends, without a grasp, when a push sends the target out of the workspace.

Metrics (README): GSR = successful grasps / grasp attempts; TCR = episodes ending with
the target grasped / episodes; APC = mean pushes per episode; PSR = pushes after which
P (the same GSP for every method) rose / pushes. 95% intervals: Wilson for the rates,
a percentile bootstrap (2,000 resamples, fixed seed) for APC. Ours against each other
method, paired by scene: the difference in TCR with a bootstrap interval over scenes and
the exact McNemar p-value (:func:`paired_tcr`).

Episodes run on the ``[run]`` executor's workers (:mod:`jpg.executor`), each with its own
env, predictor and policies (sent by the driver); per-episode records are cached in the
workdir's ``eval/episodes.jsonl`` so an interrupted evaluation resumes; a record is reused
only under the settings its method ran with (:data:`SETTINGS`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from jpg import ckpt, plots
from jpg import executor as executor_lib
from jpg import files as files_lib
from jpg import policy as policy_lib
from jpg.config import ConfigError, config_hash, from_dict, read_json, to_dict
from jpg.executor import Executor
from jpg.heuristic import heuristic_point, tray_points
from jpg.predictor import load_gsp
from jpg.progress import bar as progress_bar
from jpg.recipe import ALL_METHODS, GATED, TAU_RULES, Recipe, base_method, check_seeds, policy_run, trained_policy
from jpg.sim.config import load_scene, resolve_scene
from jpg.sim.env import PushGraspEnv
from jpg.sim.world import push_direction
from jpg.workdir import Workdir

PAPER = {  # the paper's Table I, as reported there (its baseline: height heuristic + SAC without GSP)
    "ours": {"gsr": 0.88, "tcr": 0.81, "apc": 1.9, "psr": 0.86},
    "baseline": {"gsr": 0.56, "tcr": 0.44, "apc": 5.0, "psr": 0.58},
}


# ------------------------------------------------------------------ statistics
def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of k successes in n trials (nan, nan for n = 0)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_mean(x, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    x = np.asarray(x, float)
    if len(x) == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), (n_boot, len(x)))].mean(axis=1)
    a = (1 - level) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for ``b`` and ``c`` discordant pairs (binomial, p = 1/2)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_tcr(ours: list[dict], other: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """Ours against another method on the same scenes: the paired difference in task
    completion, its 95% interval (percentile bootstrap over scenes) and the exact McNemar p."""
    if [e["seed"] for e in ours] != [e["seed"] for e in other]:
        raise ValueError("paired statistics need the same scenes in the same order for both methods")
    a = np.array([e["grasp_success"] for e in ours], float)
    b = np.array([e["grasp_success"] for e in other], float)
    d = a - b
    return {
        "diff": float(d.mean()) if len(d) else math.nan,
        "ci": bootstrap_mean(d, n_boot, seed),
        "mcnemar_p": mcnemar_exact(int(np.sum((a == 1) & (b == 0))), int(np.sum((a == 0) & (b == 1)))),
        "n": len(d),
        "ours_only": int(np.sum((a == 1) & (b == 0))),
        "other_only": int(np.sum((a == 0) & (b == 1))),
    }


OUTCOMES = ("stopped", "stopped_success", "pushes_used_up", "pushes_used_up_success", "out_of_workspace")


def outcomes(episodes: list[dict]) -> dict:
    """How the episodes ended: ``stopped`` (P reached the episode's tau, so the grasp came
    early; gated methods only), ``pushes_used_up`` (the grasp came after every push, or at
    once for ``direct``), ``out_of_workspace`` (no grasp); ``*_success``: of those, the
    grasps that lifted the target. Tells a failed gate (a confident grasp that missed)
    from a pusher that never got P up. For ``ours_or_heuristic``, also ``heuristic_chosen`` of
    ``pushes_judged``: the pushes at the heuristic's point."""
    out = dict.fromkeys(OUTCOMES, 0)
    chosen = [c for e in episodes for c in e.get("heuristic", ())]  # ours_or_heuristic's choices
    if chosen:
        out["heuristic_chosen"], out["pushes_judged"] = sum(chosen), len(chosen)
    for e in episodes:
        if e["out_of_workspace"]:
            out["out_of_workspace"] += 1
            continue
        kind = "stopped" if base_method(e["method"]) in GATED and e["p"][-1] >= e["tau"] else "pushes_used_up"
        out[kind] += 1
        out[kind + "_success"] += bool(e["grasp_success"])
    return out


def metrics(episodes: list[dict]) -> dict:
    """GSR, TCR, APC, PSR and their 95% intervals from episode records, and how the
    episodes ended (:func:`outcomes`)."""
    n = len(episodes)
    grasps = sum(e["grasped"] for e in episodes)
    succ = sum(e["grasp_success"] for e in episodes)
    pushes = [e["pushes"] for e in episodes]
    gains = [b - a for e in episodes for a, b in zip(e["p"][:-1], e["p"][1:])]
    rises = sum(g > 0 for g in gains)
    heights = [pt[2] for e in episodes for pt in e.get("points", [])]
    total_pushes = sum(pushes)
    rate = lambda k, m: k / m if m else math.nan
    return {
        "gsr": rate(succ, grasps),
        "tcr": rate(succ, n),
        "apc": float(np.mean(pushes)) if n else math.nan,
        "psr": rate(rises, total_pushes),
        "episodes": n,
        "grasps": grasps,
        "successes": succ,
        "pushes": total_pushes,
        # per push: the mean change in P, and the mean push height in the action's [-1, 1]
        # (-1: the box's bottom, the floor side; 1: its top)
        "mean_dp": float(np.mean(gains)) if gains else math.nan,
        "push_height": float(np.mean(heights)) if heights else math.nan,
        **outcomes(episodes),
        "ci": {
            "gsr": wilson(succ, grasps),
            "tcr": wilson(succ, n),
            "apc": bootstrap_mean(pushes),
            "psr": wilson(rises, total_pushes),
        },
    }


# ours_contact's corridor: half its width across the push (the closed jaw's broad side
# leads), how far it starts behind the contact point (the fingertips come down just behind
# it, and the fingers and wrist around them) and how far above the fingertips a pixel must
# stand to be in the way. Chosen on replays of ours' pushes on validation scenes, the test
# against what the simulator moved (python -m jpg.evaluate ... --replay measures it).
CONTACT_HALF_WIDTH_M = 0.02
CONTACT_BACK_M = 0.02
CONTACT_MARGIN_M = 0.0


def push_touches(obs: dict, info: dict, scene_cfg, point: np.ndarray) -> bool:
    """Whether the push at ``point`` (the action's [-1, 1]^3) would meet anything, as far as
    the depth image shows: some pixel inside the corridor the closed gripper sweeps (from
    ``CONTACT_BACK_M`` behind the contact point to ``length_m`` past it,
    ``CONTACT_HALF_WIDTH_M`` to each side) stands more than ``CONTACT_MARGIN_M`` above the
    fingertips' height. The push geometry is the env's (``jpg.sim.world.push_direction``,
    the floor clearance). A push for which this is false sweeps empty floor and moves
    nothing; the view cannot show what hides under an overhang, so it is a test of the
    image, not of the scene."""
    push = scene_cfg.push
    box = np.asarray(push.box_m, float)
    centre = np.asarray(info["target_position"], float)
    contact = centre + np.asarray(point, float) * box / 2
    tip_z = max(contact[2], push.floor_clearance_m)
    d = push_direction(centre[:2], contact[:2], push)
    x, y, height = tray_points(np.asarray(obs["depth"], float), scene_cfg.camera)
    dx, dy = x - contact[0], y - contact[1]
    along = dx * d[0] + dy * d[1]
    across = -dx * d[1] + dy * d[0]
    corridor = (along >= -CONTACT_BACK_M) & (along <= push.length_m)
    corridor &= np.abs(across) <= CONTACT_HALF_WIDTH_M
    return bool(np.any(corridor & (height > tip_z + CONTACT_MARGIN_M)))


# ------------------------------------------------------------------ episodes
STILL_P = 0.01  # ours_resample: a push that moved P by less than this is taken to have changed nothing


class Runner:
    """Everything one worker needs: env, predictor, policies (loaded lazily)."""

    def __init__(self, workdir: str | Path, recipe: Recipe):
        self.workdir = Workdir(workdir)
        self.recipe = recipe
        scene = load_scene(recipe.collect.scene)
        budget = max(recipe.eval.max_pushes, recipe.eval.gated_max_pushes or 0)
        if budget > scene.max_pushes:  # the gated methods' budget (eval.gated_max_pushes) is the eval's own
            scene = replace(scene, max_pushes=budget)
        self.env = PushGraspEnv(scene)
        self.predictor = load_gsp(self.workdir.root)
        self._policies = {}

    def policy(self, method: str):
        """``(z, p, mask, key) -> push point`` of the trained policy ``method``: its mean action,
        or for ``ours_critic`` the best of ``eval.critic_candidates`` samples under its critic;
        ``ours_resample``'s takes ``sample`` too (a sampled action when true); ``ours_contact``'s
        gives the mean action and ``eval.contact_candidates`` samples, (n + 1, 3);
        ``ours_or_heuristic``'s ``(z, p, mask, point) -> (mean point, q (2,))``, the critic's
        value of the mean action and of ``point``."""
        if method not in self._policies:
            run = self.workdir.sac(policy_run(method))
            pol, actor = policy_lib.load(run.policy)
            if base_method(method) == "ours_critic":
                critic = policy_lib.load_critic(run.policy)
                self._policies[method] = pol.best_of(actor, critic, self.recipe.eval.critic_candidates)
            elif base_method(method) == "ours_contact":
                self._policies[method] = pol.candidates(actor, self.recipe.eval.contact_candidates)
            elif base_method(method) == "ours_or_heuristic":
                greedy, q = pol.greedy(actor), pol.judge(actor, policy_lib.load_critic(run.policy))
                self._policies[method] = lambda z, p, mask, point: (greedy(z, p, mask), q(z, p, mask, point))
            elif base_method(method) == "ours_resample":
                point = pol.point(actor)  # the mean action, or with a key a sample
                self._policies[method] = lambda z, p, mask, key, sample: point(z, p, mask, key if sample else None)
            else:
                greedy = pol.greedy(actor)
                self._policies[method] = lambda z, p, mask, key: greedy(z, p, mask)
        return self._policies[method]

    def episode(self, method: str, seed: int, tau: float, max_pushes: int, frames: bool = False) -> dict:
        env, pred = self.env, self.predictor
        env.rebuild()  # the episode is the same whatever this worker ran before
        obs, info = env.reset(seed=seed)
        z, p = pred.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        ps, points, shots = [p], [], []
        in_ws = True
        base = base_method(method)
        stop_at_tau = base in GATED
        n_push = 0 if base == "direct" else max_pushes
        contact = []  # ours_contact's choices
        chose_heuristic = []  # ours_or_heuristic's
        rng = np.random.default_rng([seed, 11])  # random_gsp's points: the same for a scene, whatever runs it
        while len(points) < n_push and not (stop_at_tau and p >= tau):
            if frames:
                shots.append({"obs": obs["rgb"].copy(), "mask": obs["mask"].copy(), "p": p, "what": "push"})
            if base in ("heuristic", "heuristic_gsp"):
                a = heuristic_point(obs, info, env.cfg, self.recipe.eval.heuristic_below_top_m)
            elif base == "random_gsp":
                a = rng.uniform(-1.0, 1.0, 3).astype(np.float32)
            else:
                key = jax.random.fold_in(jax.random.PRNGKey(seed), len(points))  # the variants' samples
                if base == "ours_resample":
                    still = len(ps) >= 2 and abs(ps[-1] - ps[-2]) < STILL_P
                    a = self.policy(method)(z, p, obs["mask"], key, still)
                elif base == "ours_or_heuristic":
                    h = heuristic_point(obs, info, env.cfg, self.recipe.eval.heuristic_below_top_m)
                    mean, q = self.policy(method)(z, p, obs["mask"], h)
                    chose_heuristic.append(bool(q[1] > q[0]))
                    a = h if chose_heuristic[-1] else mean
                elif base == "ours_contact":
                    cands = self.policy(method)(z, p, obs["mask"], key)
                    pick = next((i for i, c in enumerate(cands) if push_touches(obs, info, env.cfg, c)), -1)
                    contact.append(pick)
                    a = cands[max(pick, 0)]
                else:
                    a = self.policy(method)(z, p, obs["mask"], key)
            obs, _, _, _, info = env.step({"primitive": 0, "point": a})
            if info.get("push_refused"):  # recipe.check bounds max_pushes by the scene's; this is a bug
                raise RuntimeError(f"the env refused push {len(points) + 1} of {method} on scene {seed}")
            points.append(a.tolist())
            z, p = pred.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
            ps.append(p)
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
            "method": method,
            "seed": seed,
            "tau": tau,
            "pushes": len(points),
            "p": ps,
            "points": points,
            "grasped": in_ws,
            "grasp_success": success,
            "out_of_workspace": not in_ws,
        }
        if base == "ours_contact":
            rec["contact"] = contact
        if base == "ours_or_heuristic":
            rec["heuristic"] = chose_heuristic
        if frames:
            rec["frames"] = shots
        return rec

    def close(self):
        self.env.close()


_RUNNER: Runner | None = None
_RUNNER_DIR = None


def _init_worker(files: dict[str, bytes], recipe: Recipe) -> None:
    """A worker's Runner, on the trained models the driver sent (``executor.pack``)."""
    global _RUNNER, _RUNNER_DIR
    _RUNNER_DIR = tempfile.TemporaryDirectory(prefix="jpg-eval-")
    _RUNNER = Runner(executor_lib.unpack(files, _RUNNER_DIR.name), recipe)


def _job(job: tuple) -> dict:
    method, seed, tau, max_pushes = job
    rec = _RUNNER.episode(method, seed, tau, max_pushes)
    rec["max_pushes"] = max_pushes
    rec.update(method_settings(method, _RUNNER.recipe))
    return rec


def _key(job: tuple) -> str:
    method, seed, tau, max_pushes = job
    return f"{method}|{seed}|{tau:.4f}|{max_pushes}"


# What an episode of a method depends on besides (scene, tau, max_pushes) and the trained
# models: each is written into its record and is part of its key in the cache, so a run
# with another value (a recipe's, ``--candidates``, a changed constant) runs its own episodes.
SETTINGS = {
    "ours_critic": ("critic_candidates",),
    "ours_resample": ("still_p",),
    "ours_contact": ("contact_candidates", "contact_corridor_m"),
    "heuristic": ("heuristic_below_top_m",),
    "heuristic_gsp": ("heuristic_below_top_m",),
    "ours_or_heuristic": ("heuristic_below_top_m",),
}


def method_settings(method: str, recipe: Recipe) -> dict:
    """The settings of :data:`SETTINGS` that an episode of ``method`` runs with."""
    values = {
        "critic_candidates": recipe.eval.critic_candidates,
        "still_p": STILL_P,
        "contact_candidates": recipe.eval.contact_candidates,
        "contact_corridor_m": [CONTACT_HALF_WIDTH_M, CONTACT_BACK_M, CONTACT_MARGIN_M],
        "heuristic_below_top_m": recipe.eval.heuristic_below_top_m,
    }
    return {k: values[k] for k in SETTINGS.get(base_method(method), ())}


def _cache_key(job: tuple, settings: dict) -> str:
    """An episode's key in the cache: its job and its method's settings (:data:`SETTINGS`).
    A record written before a setting was recorded lacks it, so it matches no job and that
    episode runs again."""
    key = _key(job) + "".join(f"|{k}={settings[k]!r}" for k in SETTINGS.get(base_method(job[0]), ()) if k in settings)
    return key + f"|provenance={settings.get('provenance')!r}"


def provenance(workdir: Path, recipe: Recipe, methods) -> dict[str, dict]:
    """``{method: {"ae", "gsp", "policy", "scene"}}``: the sha256 of each checkpoint payload an
    episode of the method acts with (the policy's: None for untrained methods) and the
    scene's hash. Part of every cached episode's key: after retraining in place, or in a copied
    workdir, old episodes match no job and run again."""
    wd = Workdir(workdir)
    base = {
        "ae": ckpt.metadata(wd.ae)["sha256"],
        "gsp": ckpt.metadata(wd.gsp)["sha256"],
        "scene": config_hash(load_scene(recipe.collect.scene)),
    }
    runs: dict[str, str | None] = {}
    out = {}
    for m in methods:
        run = policy_run(m) if trained_policy(m) else None
        if run is not None and run not in runs:
            folder = wd.sac(run).policy
            runs[run] = ckpt.metadata(folder)["sha256"] if ckpt.latest_step(folder) is not None else None
        out[m] = {**base, "policy": runs.get(run)}
    return out


def _absolute_scene(recipe: Recipe) -> Recipe:
    """``recipe`` with its scene file resolved here, at the driver (a path relative to this
    folder would name nothing in a worker that runs in another one)."""
    return replace(recipe, collect=replace(recipe.collect, scene=str(resolve_scene(recipe.collect.scene))))


def run_jobs(
    workdir: Path, recipe: Recipe, jobs: list[tuple], progress: bool = True, executor: Executor | None = None
) -> dict[str, dict]:
    """Run episode jobs (method, seed, tau, max_pushes) on the executor's workers (default: a
    local pool); every finished episode is appended to the cache at once, so an interrupted
    evaluation resumes."""
    wd = Workdir(workdir)
    cache_path = wd.eval_episodes
    cache_path.parent.mkdir(parents=True, exist_ok=True)
    done: dict[str, dict] = {}
    if cache_path.exists():
        for line in cache_path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash: that episode runs again
                continue
            job = (rec["method"], rec["seed"], rec["tau"], rec["max_pushes"])
            done[_cache_key(job, rec)] = rec
    prov = provenance(wd.root, recipe, {j[0] for j in jobs})
    keys = {j: _cache_key(j, method_settings(j[0], recipe) | {"provenance": prov[j[0]]}) for j in jobs}
    todo = [j for j in jobs if keys[j] not in done]
    bar = progress_bar(
        total=len(jobs), initial=len(jobs) - len(todo), desc="eval: episodes", unit="ep", progress=progress
    )
    if todo:
        models = executor_lib.pack(wd.root, [wd.ae, wd.gsp])  # every method needs them
        models |= executor_lib.pack(wd.root, [wd.policies], missing_ok=True)  # the methods that push by a policy
        own = executor is None
        executor = Executor(recipe.run) if own else executor
        try:
            with open(cache_path, "a") as f:
                for job, rec in zip(todo, executor.map(_job, todo, _init_worker, (models, _absolute_scene(recipe)))):
                    rec["provenance"] = prov[job[0]]
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                    done[keys[job]] = rec
                    bar.update(1)
        finally:
            if own:
                executor.close()
    bar.close()
    return {_key(j): done[keys[j]] for j in jobs}


def choose_tau(sweep: list[dict], rule: str, fixed: float) -> float:
    """The tau a rule picks from a validation sweep (``[{"tau", "tcr", "apc"}, ...]``):
    ``fixed``: ``fixed``; ``max_tcr``: the highest TCR, ties going to fewer pushes, then to
    the lower tau; ``max_tcr_1se``: the fewest pushes (then the lower tau) among the taus
    whose TCR is within one standard error of the highest. That error is a heuristic: the
    binomial one of the highest TCR over the sweep's ``episodes`` (validation scenes times
    training seeds, pooled as if independent), with two successes and two failures added
    (Agresti-Coull) so that it stays positive at a TCR of 0 or 1. Neighbouring taus run the
    same scenes with the same policy, so their difference is less noisy than that; the rule
    leans to fewer pushes. On 100 validation scenes the highest TCR among neighbouring taus
    is often a few episodes' luck (README, the second paper run), while the pushes it costs
    are not."""
    if rule == "fixed" or not sweep:
        return fixed
    if rule == "max_tcr":
        return min(sweep, key=lambda q: (-q["tcr"], q["apc"], q["tau"]))["tau"]
    if rule == "max_tcr_1se":
        if any("episodes" not in q for q in sweep):
            raise ValueError(
                "tau rule 'max_tcr_1se' needs each sweep point's 'episodes' (a sweep from older code lacks it)"
            )
        best = max(sweep, key=lambda q: q["tcr"])
        n = best["episodes"]
        p = (best["tcr"] * n + 2.0) / (n + 4.0)
        se = math.sqrt(p * (1.0 - p) / n)
        near = [q for q in sweep if q["tcr"] >= best["tcr"] - se - 1e-12]
        return min(near, key=lambda q: (q["apc"], q["tau"]))["tau"]
    raise ValueError(f"unknown tau rule {rule!r}; expected one of {', '.join(TAU_RULES)}")


def attach_critics(workdir: Path, names: list[str]) -> None:
    """ours_critic's and ours_or_heuristic's runs need their critic in the policy checkpoint the
    workers get: copy it from the training checkpoint of a run saved with its actor only
    (:func:`jpg.policy.attach_critic`)."""
    wd = Workdir(workdir)
    for run in dict.fromkeys(policy_run(n) for n in names if base_method(n) in ("ours_critic", "ours_or_heuristic")):
        if policy_lib.attach_critic(wd.sac(run).policy, wd.sac(run).ckpt):
            print(f"[eval] copied the critic of {run} into {wd.sac(run).policy}")


def _runs_of(recipe: Recipe, method: str) -> list[str]:
    """The episode names of a column: one per training seed for a trained policy."""
    policy = trained_policy(method)
    if policy is not None:
        return [method + r.name[len(policy) :] for r in recipe.sac_runs(policy)]
    return [method] * len(recipe.training_seeds)  # no training seed: the same episodes for each


def across_seeds(values: list[float]) -> dict:
    """Mean and 95% t-interval of one figure over training seeds (the interval is nan for one)."""
    x = np.asarray(values, float)
    if len(x) < 2:
        return {"mean": float(x.mean()) if len(x) else math.nan, "ci": (math.nan, math.nan), "n": len(x)}
    half = T_975[min(len(x) - 1, len(T_975)) - 1] * x.std(ddof=1) / math.sqrt(len(x))
    return {"mean": float(x.mean()), "ci": (float(x.mean() - half), float(x.mean() + half)), "n": len(x)}


# Student's t quantile 0.975 for 1..10 degrees of freedom (then about 2.2)
T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def validation_sweep(workdir: Path, recipe: Recipe, progress: bool = True, executor: Executor | None = None) -> list:
    """``ours`` on the validation scenes at every tau of ``eval.sweep_taus`` (and
    ``eval.tau_threshold``): ``[{"tau", "tcr", "apc", "gsr", "ci", "per_seed_tcr",
    "episodes"}]``, the figures averaged over the training seeds' policies (``episodes``:
    scenes times seeds). Tau is chosen on it; the test
    scenes are not touched."""
    return _sweep(workdir, recipe, progress, executor)[0]


def _sweep(workdir: Path, recipe: Recipe, progress: bool, executor: Executor | None) -> tuple[list, dict]:
    """:func:`validation_sweep` and its episode records (:func:`run_jobs`' dict)."""
    cfg = recipe.eval
    val_seeds = recipe.validation_seeds()
    if not val_seeds:
        return [], {}
    taus = sorted(set(cfg.sweep_taus) | {cfg.tau_threshold})
    ours_runs = _runs_of(recipe, "ours")
    val_jobs = [(r, s, t, cfg.pushes(r)) for r in ours_runs for t in taus for s in val_seeds]
    recs = run_jobs(workdir, recipe, val_jobs, progress, executor)
    sweep = []
    for t in taus:
        per = [metrics([recs[_key((r, s, t, cfg.pushes(r)))] for s in val_seeds]) for r in ours_runs]
        point = {k: float(np.mean([m[k] for m in per])) for k in ("tcr", "apc", "gsr")}
        sweep.append(
            {
                "tau": t,
                **point,
                "ci": per[0]["ci"] if len(per) == 1 else None,
                "per_seed_tcr": [m["tcr"] for m in per],
                "episodes": len(val_seeds) * len(ours_runs),
            }
        )
    return sweep, recs


def sweep_text(sweep: list[dict], rule: str, fixed: float) -> str:
    """The validation sweep as lines (TCR per tau, per training seed) and the tau ``rule`` picks."""
    lines = ["validation sweep of ours (TCR averaged over the training seeds; per seed in brackets)"]
    for q in sweep:
        seeds = ", ".join(f"{t:.0%}" for t in q["per_seed_tcr"])
        lines.append(f"  tau {q['tau']:.2f}: TCR {q['tcr']:.1%} [{seeds}]  GSR {q['gsr']:.1%}  APC {q['apc']:.2f}")
    lines.append(f"tau_rule {rule} picks tau = {choose_tau(sweep, rule, fixed):g}")
    has_episodes = all("episodes" in q for q in sweep)
    others = [r for r in TAU_RULES if r not in (rule, "fixed") and (r != "max_tcr_1se" or has_episodes)]
    if others:
        lines.append("  (" + "; ".join(f"{r} would pick {choose_tau(sweep, r, fixed):g}" for r in others) + ")")
    return "\n".join(lines)


def compare_runs(
    a: Path, recipe_a: Recipe, b: Path, recipe_b: Recipe, progress: bool = True, executor: Executor | None = None
) -> dict:
    """Ours of run ``a`` against ours of run ``b`` (two workdirs: a variant and its baseline)
    on the same validation scenes, each at the tau its own rule picks from its own
    validation sweep (:func:`validation_sweep`), paired by scene for each training seed,
    and the mean difference over the seeds with its t-interval across them. The test
    scenes are not touched."""
    seeds = recipe_a.validation_seeds()
    if not seeds or seeds != recipe_b.validation_seeds():
        raise ValueError(
            "the two runs must share their validation scenes (the same seeds.validation and "
            f"eval.validation_scenes); got {len(seeds)} and {len(recipe_b.validation_seeds())} from "
            f"{recipe_a.seeds.validation[0]} and {recipe_b.seeds.validation[0]}"
        )
    if len(recipe_a.training_seeds) != len(recipe_b.training_seeds):
        raise ValueError(
            f"the two runs must have as many training seeds: {list(recipe_a.training_seeds)} and "
            f"{list(recipe_b.training_seeds)}"
        )
    side = {}
    for name, wd, r in (("a", a, recipe_a), ("b", b, recipe_b)):
        check_seeds(r, wd, require_sac=True)
        sweep, recs = _sweep(wd, r, progress, executor)
        tau = choose_tau(sweep, r.eval.tau_rule, r.eval.tau_threshold)
        eps = [[recs[_key((run, s, tau, r.eval.pushes(run)))] for s in seeds] for run in _runs_of(r, "ours")]
        side[name] = {
            "workdir": str(wd),
            "tau": tau,
            "gated_max_pushes": r.eval.pushes("ours"),
            "sweep": sweep,
            "episodes": eps,
        }
    per_seed = [paired_tcr(x, y) for x, y in zip(side["a"]["episodes"], side["b"]["episodes"])]
    diffs = [d["diff"] for d in per_seed]
    return {
        "block": "validation",
        "scenes": [seeds[0], seeds[-1]],
        **{k: {kk: v for kk, v in side[k].items() if kk != "episodes"} for k in ("a", "b")},
        "tcr": {k: [metrics(e)["tcr"] for e in side[k]["episodes"]] for k in ("a", "b")},
        "per_seed": per_seed,
        "diff": float(np.mean(diffs)),
        "ci_across_seeds": across_seeds(diffs)["ci"],
    }


def _side(side: dict) -> str:
    return f"tau {side['tau']:g}, at most {side['gated_max_pushes']} pushes"


def compare_runs_text(res: dict) -> str:
    lines = [
        f"ours of {res['a']['workdir']} ({_side(res['a'])}) against ours of {res['b']['workdir']} "
        f"({_side(res['b'])}), validation scenes {res['scenes'][0]}-{res['scenes'][1]}:"
    ]
    for k, (d, ta, tb) in enumerate(zip(res["per_seed"], res["tcr"]["a"], res["tcr"]["b"])):
        lines.append(
            f"  training seed #{k}: TCR {ta:.1%} vs {tb:.1%}, {100 * d['diff']:+.1f} points "
            f"[{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}], {d['ours_only']} / {d['other_only']}, "
            f"McNemar p = {d['mcnemar_p']:.3g}"
        )
    lo, hi = res["ci_across_seeds"]
    lines.append(
        f"  mean over seeds: {100 * res['diff']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}] (t, across seeds)"
    )
    return "\n".join(lines)


def evaluate(workdir: Path, recipe: Recipe, progress: bool = True, executor: Executor | None = None) -> dict:
    """Choose tau on the validation scenes, then run every method once on the test scenes;
    returns results.json's dict (see the module docstring).

    With several training seeds, tau is chosen on the validation TCR averaged over the
    seeds' policies; each seed's table is in ``per_seed``; ``methods`` and ``paired``
    are then the means over seeds, each with a 95% t-interval across seeds (``across``),
    and ``paired[m]["mcnemar_p"]`` is the largest of the seeds' p-values.
    """
    cfg = recipe.eval
    check_seeds(recipe, workdir, require_sac=any(trained_policy(m) for m in cfg.methods))
    val_seeds, test_seeds = recipe.validation_seeds(), recipe.test_seeds()
    sweep = validation_sweep(workdir, recipe, progress, executor) if "ours" in cfg.methods else []
    tau = choose_tau(sweep, cfg.tau_rule, cfg.tau_threshold)
    names = {m: _runs_of(recipe, m) for m in cfg.methods}
    per_seed = seed_tables(workdir, recipe, names, test_seeds, tau, "ours", progress, executor)
    if len(per_seed) == 1:
        methods, paired = per_seed[0]["methods"], per_seed[0]["paired"]
    else:
        # a trained policy: the mean over its seeds with a t-interval across them; a method
        # without a training seed ran the same episodes for every seed: its one table
        methods = {
            m: _mean_table([t["methods"][m] for t in per_seed]) if trained_policy(m) else per_seed[0]["methods"][m]
            for m in cfg.methods
        }
        paired = {
            m: {
                "diff": float(np.mean([t["paired"][m]["diff"] for t in per_seed])),
                "ci": across_seeds([t["paired"][m]["diff"] for t in per_seed])["ci"],
                "mcnemar_p": max(t["paired"][m]["mcnemar_p"] for t in per_seed),
                "n": sum(t["paired"][m]["n"] for t in per_seed),
                "ours_only": sum(t["paired"][m]["ours_only"] for t in per_seed),
                "other_only": sum(t["paired"][m]["other_only"] for t in per_seed),
            }
            for m in per_seed[0]["paired"]
        }
    return {
        "methods": methods,
        "per_seed": per_seed,
        "training_seeds": list(recipe.training_seeds),
        "seeds": test_seeds,
        "seed_blocks": recipe.seeds.as_dict(),
        "validation_seeds": [val_seeds[0], val_seeds[-1]] if val_seeds else [],
        "tau": {"value": tau, "rule": cfg.tau_rule, "validation_scenes": len(val_seeds), "sweep": sweep},
        "paired": paired,
        "max_pushes": cfg.max_pushes,
        "gated_max_pushes": cfg.pushes("ours"),
        "paper": PAPER,
    }


def seed_tables(
    workdir: Path,
    recipe: Recipe,
    names: dict[str, list[str]],
    seeds: list[int],
    tau: float,
    reference: str,
    progress: bool = True,
    executor: Executor | None = None,
) -> list[dict]:
    """Run every method's episodes on ``seeds`` at ``tau`` (``names``: each method's runs,
    one per training seed; cached, :func:`run_jobs`) and make one table per training seed:
    each method's metrics (its k-th run's episodes) and ``reference`` against every other
    method, paired by scene (none when ``reference`` is not among them)."""
    attach_critics(workdir, [n for ns in names.values() for n in ns])
    jobs = ((n, s, tau, recipe.eval.pushes(n)) for ns in names.values() for n in ns for s in seeds)
    recs = run_jobs(workdir, recipe, list(dict.fromkeys(jobs)), progress, executor)
    out = []
    for k, seed in enumerate(recipe.training_seeds):
        eps = {m: [recs[_key((ns[k], s, tau, recipe.eval.pushes(ns[k])))] for s in seeds] for m, ns in names.items()}
        ref = eps.get(reference)
        paired = {m: paired_tcr(ref, e) for m, e in eps.items() if m != reference} if ref is not None else {}
        out.append({"training_seed": seed, "methods": {m: metrics(e) for m, e in eps.items()}, "paired": paired})
    return out


def _mean_table(tables: list[dict]) -> dict:
    """One method's figures averaged over training seeds, each with its interval across them."""
    out = {k: float(np.mean([t[k] for t in tables])) for k in ("gsr", "tcr", "apc", "psr")}
    out["across"] = {k: across_seeds([t[k] for t in tables]) for k in ("gsr", "tcr", "apc", "psr")}
    out["ci"] = {k: out["across"][k]["ci"] for k in ("gsr", "tcr", "apc", "psr")}
    for k in ("episodes", "grasps", "successes", "pushes", *OUTCOMES):
        out[k] = sum(t[k] for t in tables)
    return out


# ------------------------------------------------------------------ report and figures
def filmstrip(workdir: Path, recipe, path: Path, tau: float, max_seeds: int = 30) -> dict | None:
    """The paper's Fig. 5: one episode of ``ours`` (the first test scene that needs a push)."""
    runner = Runner(workdir, recipe)
    try:
        cfg = recipe.eval
        rec = None
        first = recipe.seeds.test[0]  # the test block's first scenes (an illustration, no figure of the table)
        for s in range(first, min(first + max_seeds, recipe.seeds.test[1] + 1)):
            r = runner.episode("ours", s, tau, cfg.pushes("ours"), frames=True)
            if r["pushes"] >= 1:
                rec = r
                break
        if rec is None:
            return None
    finally:
        runner.close()
    shots = rec.pop("frames")
    fig, axes = plots.subplots(1, len(shots), figsize=(2.8 * len(shots), 3.4), squeeze=False)
    for i, sh in enumerate(shots):
        ax = axes[0, i]
        ax.imshow(sh["obs"], interpolation="nearest")
        if sh["mask"] is not None and sh["mask"].any():
            ax.contour(sh["mask"], levels=[0.5], colors="white", linewidths=1.5)
        title = f"before push {i + 1}" if sh["what"] == "push" else sh["what"]
        if not math.isnan(sh["p"]):
            title += f"\nP = {sh['p']:.2f}"
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle(
        f"Our policy on test scene {rec['seed']} (the overhead observation at each step; white: the target)",
        fontsize=10,
    )
    plots.save(fig, path, dpi=110, rect=(0, 0, 1, 0.9))
    return rec


def plot_sweep(results: dict, path: Path) -> None:
    """TCR and APC of ours against tau on the validation scenes, the chosen tau marked."""
    pts = results["tau"]["sweep"]
    if not pts:
        return
    t = [q["tau"] for q in pts]
    fig, ax = plots.subplots(figsize=(6, 4))
    tcr = [q["tcr"] for q in pts]
    ax.plot(t, tcr, "o-", color="tab:blue", label="TCR")
    if all(q.get("ci") for q in pts):  # one training seed: the Wilson band; several: each seed's curve
        ax.fill_between(
            t, [q["ci"]["tcr"][0] for q in pts], [q["ci"]["tcr"][1] for q in pts], color="tab:blue", alpha=0.15
        )
    else:
        for k in range(len(pts[0]["per_seed_tcr"])):
            ax.plot(t, [q["per_seed_tcr"][k] for q in pts], color="tab:blue", alpha=0.3, lw=0.8)
    ax.set_xlabel("threshold tau on P")
    ax.set_ylabel("task completion rate", color="tab:blue")
    ax.set_ylim(0, 1)
    ax2 = ax.twinx()
    ax2.plot(t, [q["apc"] for q in pts], "s--", color="tab:red", label="APC")
    ax2.set_ylabel("average push count", color="tab:red")
    ax2.set_ylim(0, max(5.0, max(q["apc"] for q in pts)))
    ax.axvline(results["tau"]["value"], color="grey", ls=":", lw=1, label="chosen")
    ax.set_title(
        f"Threshold sweep on {results['tau']['validation_scenes']} validation scenes "
        f"(chosen: {results['tau']['value']:g}, rule {results['tau']['rule']})",
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    plots.save(fig, path)


def plot_frontier(curves: list[tuple[str, list[dict], float]], path: Path, scenes: int) -> None:
    """Validation sweeps as task completion against pushes per episode, one curve per
    ``(label, sweep, chosen tau)``, each point named by its tau and the chosen one ringed:
    where two runs, or two budgets, trade pushes for completed tasks."""
    fig, ax = plots.subplots(figsize=(6, 4.5))
    for (label, sweep, chosen), color in zip(curves, ("tab:blue", "tab:orange", "tab:green", "tab:red")):
        apc, tcr = [q["apc"] for q in sweep], [q["tcr"] for q in sweep]
        ax.plot(apc, tcr, "o-", color=color, label=label)
        for q in sweep:
            ax.annotate(f"{q['tau']:g}", (q["apc"], q["tcr"]), textcoords="offset points", xytext=(4, -10), fontsize=7)
            if q["tau"] == chosen:
                ax.plot(q["apc"], q["tcr"], "o", ms=13, mfc="none", mec=color)
    ax.set_xlabel("average push count (APC)")
    ax.set_ylabel("task completion rate (TCR)")
    ax.set_title(f"Validation sweeps of ours on {scenes} scenes (tau at each point; ringed: chosen)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    plots.save(fig, path)


def _fmt_rate(m: dict, k: str) -> str:
    v, (lo, hi) = m[k], m["ci"][k]
    if math.isnan(v):
        return "n/a"
    return f"{100 * v:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _fmt_apc(m: dict) -> str:
    lo, hi = m["ci"]["apc"]
    return f"{m['apc']:.2f} [{lo:.2f}, {hi:.2f}]"


def table(results: dict) -> str:
    """Markdown: our Table I (with 95% intervals) beside the paper's reported figures."""
    ms = results["methods"]
    names = [m for m in ALL_METHODS if m in ms]
    head = "| Metric | " + " | ".join(names) + " | paper: ours | paper: baseline |"
    sep = "|---" * (len(names) + 3) + "|"
    rows = []
    for k, label in (("gsr", "GSR"), ("tcr", "TCR"), ("apc", "APC"), ("psr", "PSR")):
        cells = [(_fmt_apc(ms[m]) if k == "apc" else _fmt_rate(ms[m], k)) for m in names]
        paper = [f"{PAPER[w][k]:.1f}" if k == "apc" else f"{100 * PAPER[w][k]:.0f}%" for w in ("ours", "baseline")]
        rows.append(f"| {label} | " + " | ".join(cells + paper) + " |")
    n = len(results.get("seeds", [])) or (ms[names[0]]["episodes"] if names else 0)
    k = len(results.get("training_seeds", [0]))
    spread = (
        f"; a trained policy's figures are the means over {k} training seeds, with 95% t-intervals across them, "
        "the other methods' Wilson (bootstrap for APC) intervals over the scenes"
        if k > 1
        else " (brackets: 95% intervals)"
    )
    return "\n".join([head, sep, *rows]) + (
        f"\n\nMeasured in this run on {n} test scenes{spread}; the 'paper:' columns are the paper's reported figures."
    )


def paired_table(results: dict) -> str:
    """Markdown: ours against every other method on the same test scenes."""
    rows = ["| ours vs | TCR difference [95%] | ours only / other only | McNemar p (exact) |", "|---|---|---|---|"]
    for m in ALL_METHODS:
        q = results.get("paired", {}).get(m)
        if q is None:
            continue
        lo, hi = q["ci"]
        rows.append(
            f"| {m} | {100 * q['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] points | "
            f"{q['ours_only']} / {q['other_only']} | {q['mcnemar_p']:.3g} |"
        )
    return "\n".join(rows)


def _per_seed_lines(results: dict) -> list[str]:
    """With several training seeds: each seed's TCR per method, and what the table's means are."""
    per = results.get("per_seed", [])
    if len(per) < 2:
        return []
    names = [m for m in ALL_METHODS if m in results["methods"]]
    lines = [
        f"Trained with {len(per)} seeds {results['training_seeds']}: the table gives the means over seeds with "
        "95% t-intervals across them, the paired rows the mean difference and the largest McNemar p.",
        "",
        "| training seed | " + " | ".join(f"TCR {m}" for m in names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for t in per:
        cells = [f"{100 * t['methods'][m]['tcr']:.0f}%" for m in names]
        lines.append(f"| {t['training_seed']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _budget_sentence(results: dict) -> str:
    """How many pushes each kind of method had, naming only the methods of the table."""
    ms = results["methods"]
    gated = [m for m in ALL_METHODS if m in ms and m in GATED]
    others = [m for m in ALL_METHODS if m in ms and m not in GATED and m != "direct"]
    parts = []
    if gated:
        verb = "pushes" if len(gated) == 1 else "push"
        parts.append(
            f"{', '.join(gated)} {verb} at most {results.get('gated_max_pushes', results['max_pushes'])} times"
        )
    if others:
        parts.append(f"{' and '.join(others)} {results['max_pushes']} times")
    return f"{'; '.join(parts)}. " if parts else ""


def write_report(workdir: Path, results: dict, recipe, extra: dict) -> Path:
    lines = [
        f"# jpg: Table I from run `{recipe.name}`",
        "",
        table(results),
        "",
        "Metrics: GSR = successful grasps / grasp attempts; TCR = episodes that end with the target grasped /",
        "episodes; APC = pushes per episode; PSR = pushes after which P rose / pushes (the same GSP for every",
        f"method). tau = {results['tau']['value']:g}, chosen by the rule '{results['tau']['rule']}' on "
        f"{results['tau']['validation_scenes']} validation scenes. {_budget_sentence(results)}The",
        "paper's columns are its reported figures (its baseline is a height heuristic with a SAC trained without",
        "the GSP), not ours. heuristic_gsp and random_gsp push at the heuristic's or random points but stop like",
        "ours (P >= tau), so ours against them isolates the learnt push point from the gate.",
        "",
        "Paired on the same test scenes (the bootstrap interval and the exact McNemar test use the scene pairs):",
        "",
        paired_table(results),
        "",
        *_per_seed_lines(results),
        f"Test scenes: seeds {results['seeds'][0]} .. {results['seeds'][-1]} ({len(results['seeds'])}); seed "
        f"blocks {results['seed_blocks']} (training, validation and test disjoint, checked).",
        "",
    ]
    for k, v in extra.items():
        lines.append(f"- {k}: {v}")
    lines += [
        "",
        "Figures: `figures/gsp_accuracy.png` (Fig. 3), `figures/sac_reward.png` (Fig. 4),",
        "`figures/filmstrip.png` (Fig. 5), `figures/grasp_success_training.png` (Fig. 6),",
        "`figures/threshold_sweep.png` (TCR and APC against tau, validation scenes).",
        "",
    ]
    path = Workdir(workdir).report
    files_lib.write_bytes(path, "\n".join(lines).encode())
    return path


# ------------------------------------------------------------------ comparisons on validation
def compare(
    workdir: Path,
    recipe: Recipe,
    methods: list[str],
    tau: float,
    scenes: int | None = None,
    progress: bool = True,
    executor: Executor | None = None,
) -> dict:
    """Methods on the validation scenes (never the test block) with one tau: each one's
    table and the first against every other, paired by scene. This is where a choice
    between variants (``ours`` or ``ours_critic``, say) is made before Table I."""
    if not methods:
        raise ValueError(f"--methods names no method; expected one or more of {', '.join(ALL_METHODS)}")
    if not (isinstance(tau, (int, float)) and math.isfinite(tau) and 0.0 <= tau <= 1.0):
        raise ValueError(f"--tau must be a number in [0, 1], got {tau}")
    for m in methods:
        if base_method(m) not in ALL_METHODS:
            raise ValueError(f"unknown method {m!r}; expected one of {', '.join(ALL_METHODS)}")
        if m != base_method(m):
            raise ValueError(
                f"method {m!r} names a training seed; expected the method alone ({base_method(m)!r}), "
                "which runs once per training seed of the recipe"
            )
    if scenes is not None and scenes < 1:
        raise ValueError(f"--scenes must be at least 1, got {scenes}")
    first, last = recipe.seeds.validation
    seeds = recipe.validation_seeds() if scenes is None else list(range(first, min(first + scenes, last + 1)))
    if not seeds:
        raise ValueError("no validation scenes: eval.validation_scenes is 0; give --scenes N")
    check_seeds(recipe, workdir, require_sac=any(trained_policy(m) for m in methods))
    names = {m: _runs_of(recipe, m) for m in methods}
    per_seed = seed_tables(workdir, recipe, names, seeds, tau, methods[0], progress, executor)
    return {
        "scenes": [seeds[0], seeds[-1]],
        "block": "validation",
        "tau": tau,
        "reference": methods[0],
        "critic_candidates": recipe.eval.critic_candidates,
        "contact_candidates": recipe.eval.contact_candidates,
        "max_pushes": recipe.eval.max_pushes,
        "gated_max_pushes": recipe.eval.pushes("ours"),
        "runs": names,
        "per_seed": per_seed,
    }


MOVED_M = 0.001  # replay_pushes: a block whose centre moved less than this was not moved


def replay_pushes(workdir: Path, recipe: Recipe, result: dict, progress: bool = True) -> dict:
    """What the pushes of :func:`compare`'s episodes did: each run's cached episodes replayed
    in the env (the simulator is deterministic, so they are the same episodes), recording
    before every push whether :func:`push_touches` says it meets something, and after it
    whether any block's centre moved by ``MOVED_M`` or more (a block turned in place counts
    as not moved). Per run: pushes, the still
    ones (P moved by less than ``STILL_P``) and how many of those moved no block, the
    episodes that used up their budget, the pushes after which P differs from the episode's
    by more than 1e-5 (``p_differs``, 0 unless the replay is not the episode), and the
    test's agreement with the simulator
    (``touch_vs_moved``: ``[[empty, not moved], [empty, moved]], [[meets, not moved], [meets,
    moved]]``)."""
    tau, (first, last) = result["tau"], result["scenes"]
    runner = Runner(workdir, recipe)
    env = runner.env
    out = {}
    try:
        # a method without a trained policy has one name for every training seed: replay it once
        names = list(dict.fromkeys(n for ns in result["runs"].values() for n in ns))
        jobs = [(n, s, tau, recipe.eval.pushes(n)) for n in names for s in range(first, last + 1)]
        recs = run_jobs(workdir, recipe, jobs, progress=False)
        for n in names:
            eps = [recs[_key((n, s, tau, recipe.eval.pushes(n)))] for s in range(first, last + 1)]
            counts = {"pushes": 0, "still": 0, "still_unmoved": 0, "episodes_out_of_pushes": 0, "p_differs": 0}
            confusion = np.zeros((2, 2), int)
            bar = progress_bar(eps, desc=f"replay {n}", unit="ep", progress=progress)
            for rec in bar:
                env.rebuild()
                obs, info = env.reset(seed=rec["seed"])
                # as outcomes(): the budget used up, the target still there (and, if gated, P < tau)
                counts["episodes_out_of_pushes"] += (
                    not rec["out_of_workspace"]
                    and rec["pushes"] == rec["max_pushes"]
                    and (base_method(n) not in GATED or rec["p"][-1] < tau)
                )
                for i, a in enumerate(rec["points"]):
                    touches = push_touches(obs, info, env.cfg, np.asarray(a))
                    w = env.world
                    before = np.array([w.pose(b)[0] for b in w.blocks])
                    obs, _, _, _, info = env.step({"primitive": 0, "point": np.asarray(a, np.float32)})
                    _, p = runner.predictor.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
                    counts["p_differs"] += abs(p - rec["p"][i + 1]) > 1e-5  # 0 unless the replay is not the episode
                    after = np.array([w.pose(b)[0] for b in w.blocks])
                    moved = len(after) != len(before) or float(np.abs(after - before).max()) >= MOVED_M
                    still = abs(rec["p"][i + 1] - rec["p"][i]) < STILL_P
                    counts["pushes"] += 1
                    counts["still"] += still
                    counts["still_unmoved"] += still and not moved
                    confusion[int(touches), int(moved)] += 1
            bar.close()
            out[n] = {**counts, "touch_vs_moved": confusion.tolist()}
    finally:
        runner.close()
    return out


def replay_text(replay: dict) -> str:
    """:func:`replay_pushes`' counts, one line per run."""
    lines = ["what the pushes did (replayed; a block moved: its centre by 1 mm or more)"]
    for n, r in replay.items():
        (e0, e1), (t0, t1) = r["touch_vs_moved"]
        lines.append(
            f"  {n:<20} {r['pushes']} pushes, {r['still']} still (P within {STILL_P}), {r['still_unmoved']} of them "
            f"moved no block; {r['episodes_out_of_pushes']} episodes used up their pushes; push_touches: "
            f"{e0 + e1} called empty ({e0} moved nothing), {t0 + t1} meeting something ({t1} moved a block)"
            + (f"; P differs from the episode's after {r['p_differs']} pushes" if r["p_differs"] else "")
        )
    return "\n".join(lines)


def compare_text(result: dict) -> str:
    """The comparison as one table per training seed (TCR, GSR, APC) and its paired lines."""
    lines = [
        f"validation scenes {result['scenes'][0]}-{result['scenes'][1]}, tau {result['tau']:g}, "
        f"{result['reference']} against each other method; the gated methods push at most "
        f"{result['gated_max_pushes']} times, the others {result['max_pushes']}"
    ]
    for t in result["per_seed"]:
        lines.append(f"\ntraining seed {t['training_seed']}:")
        for m, v in t["methods"].items():
            lo, hi = v["ci"]["tcr"]
            lines.append(
                f"  {m:14s} TCR {v['tcr']:.1%} [{lo:.0%}, {hi:.0%}]  GSR {v['gsr']:.1%}  APC {v['apc']:.2f}"
                f"  ({v['episodes']} episodes)"
            )
            lines.append(
                f"  {'':14s} P >= tau: {v['stopped_success']} / {v['stopped']} lifted; pushes used up: "
                f"{v['pushes_used_up_success']} / {v['pushes_used_up']}; target out: {v['out_of_workspace']}; "
                f"per push: dP {v['mean_dp']:+.3f}, height {v['push_height']:+.2f}"
                + (
                    f"; the heuristic's point: {v['heuristic_chosen']} of {v['pushes_judged']} pushes"
                    if "heuristic_chosen" in v
                    else ""
                )
            )
        for m, d in t["paired"].items():
            lines.append(
                f"  {result['reference']} - {m}: {100 * d['diff']:+.1f} points "
                f"[{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}], {d['ours_only']} / {d['other_only']}, "
                f"McNemar p = {d['mcnemar_p']:.3g}"
            )
    return "\n".join(lines)


def _curve_label(root: Path, recipe: Recipe) -> str:
    return f"{Path(root).name}, at most {recipe.eval.pushes('ours')} pushes"


def _workdir_recipe(wd: Workdir, args, gated_max_pushes: int | None = None) -> Recipe:
    """A workdir's recipe with the command line's overrides (workers, candidates, --sweep's
    scenes, and ``gated_max_pushes`` where given)."""
    if not wd.recipe.is_file():
        raise FileNotFoundError(f"{wd.recipe} is missing: not a python -m jpg.train workdir")
    recipe = from_dict(Recipe, read_json(wd.recipe, "the run's recipe"), source=str(wd.recipe))
    if args.workers is not None:
        recipe = replace(recipe, run=replace(recipe.run, workers=args.workers))
    if args.candidates is not None:
        ev = replace(recipe.eval, critic_candidates=args.candidates, contact_candidates=args.candidates)
        recipe = replace(recipe, eval=ev)
    if args.sweep and args.scenes is not None:
        if args.scenes < 1:
            raise ValueError(f"--scenes must be at least 1, got {args.scenes}")
        recipe = replace(recipe, eval=replace(recipe.eval, validation_scenes=args.scenes))
    if gated_max_pushes is not None:
        if not 0 <= gated_max_pushes <= 50:
            raise ValueError(f"--gated-max-pushes must be in [0, 50], got {gated_max_pushes}")
        recipe = replace(recipe, eval=replace(recipe.eval, gated_max_pushes=gated_max_pushes))
    # the overrides pass the recipe's own bounds (--workers 5000 and --candidates 0 went through on 2c54bda)
    return from_dict(Recipe, to_dict(recipe), source=f"{wd.recipe} with the command line's options")


def main(argv: list[str] | None = None) -> int:
    """``python -m jpg.evaluate``: compare methods on a finished run's validation scenes."""
    parser = argparse.ArgumentParser(
        prog="python -m jpg.evaluate",
        description="Compare methods of a trained run on its validation scenes (where choices are made; "
        "Table I's test scenes are never used here). Episodes are cached in the run's eval/episodes.jsonl.",
    )
    parser.add_argument("--workdir", required=True, help="a python -m jpg.train workdir whose sac stage finished")
    parser.add_argument("--methods", default="ours,ours_critic", help="comma-separated; the first is the reference")
    parser.add_argument("--tau", type=float, help="the stop threshold (default: the run's chosen tau)")
    parser.add_argument(
        "--sweep",
        action="store_true",
        help="instead: ours on the validation scenes at every tau of eval.sweep_taus, and the tau the recipe's "
        "rule picks (what the eval stage does before Table I, without the test scenes)",
    )
    parser.add_argument(
        "--against",
        metavar="WORKDIR",
        help="with --sweep: also sweep this other run and compare the two runs' ours, each at its own chosen tau, "
        "paired by validation scene for each training seed",
    )
    parser.add_argument(
        "--scenes", type=int, help="the validation block's first N scenes (default: eval.validation_scenes)"
    )
    parser.add_argument(
        "--candidates", type=int, help="the sampled actions of ours_critic and ours_contact (default: the recipe's)"
    )
    parser.add_argument(
        "--gated-max-pushes",
        type=int,
        metavar="N",
        help="the push budget of ours and the other gated methods in this run (not --against's; default: the "
        "recipe's eval.gated_max_pushes): --sweep --gated-max-pushes 8 --against THE_SAME_WORKDIR compares budgets",
    )
    parser.add_argument(
        "--replay",
        action="store_true",
        help="then replay the compared episodes in the env and count what their pushes moved (jpg.evaluate."
        "replay_pushes): still pushes, pushes that moved nothing, and push_touches against the simulator",
    )
    parser.add_argument("--workers", type=int, help="worker processes (default: the recipe's [run] workers)")
    parser.add_argument("--json", help="also write the comparison here")
    parser.add_argument(
        "--plot", metavar="PNG", help="with --sweep: TCR against APC of the sweep (and --against's) as a figure"
    )
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    locks = contextlib.ExitStack()  # one process per workdir: this one and --against's
    try:
        for root in dict.fromkeys(
            [Workdir(args.workdir).root, *([Workdir(args.against).root] if args.against else [])]
        ):
            if root.is_dir():
                locks.enter_context(files_lib.WorkdirLock(root, "python -m jpg.evaluate"))
    except files_lib.BusyError as e:
        locks.close()
        print(f"error: {e}", file=sys.stderr)
        return 2
    with locks:
        return _main(args)


def _main(args) -> int:
    wd = Workdir(args.workdir)
    try:
        if (args.against or args.plot) and not args.sweep:
            raise ValueError(f"{'--against' if args.against else '--plot'} works on sweeps: give --sweep too")
        if args.replay and args.sweep:
            raise ValueError("--replay replays a comparison's episodes: leave out --sweep")
        recipe = _workdir_recipe(wd, args, args.gated_max_pushes)
        if args.sweep:
            res = None
            if args.against:  # both runs' sweeps, this one's first
                other = Workdir(args.against)
                other_recipe = _workdir_recipe(other, args)
                res = compare_runs(wd.root, recipe, other.root, other_recipe, not args.no_progress)
                sweep = res["a"]["sweep"]
            else:
                check_seeds(recipe, wd.root, require_sac=True)
                sweep = validation_sweep(wd.root, recipe, progress=not args.no_progress)
            print(sweep_text(sweep, recipe.eval.tau_rule, recipe.eval.tau_threshold))
            out = {"block": "validation", "sweep": sweep}
            if res is not None:
                print(f"\n--against {args.against}:")
                print(sweep_text(res["b"]["sweep"], other_recipe.eval.tau_rule, other_recipe.eval.tau_threshold))
                print()
                print(compare_runs_text(res))
                out["against"] = res
            if args.json:
                files_lib.write_json(args.json, out)
            if args.plot:
                tau = res["a"]["tau"] if res else choose_tau(sweep, recipe.eval.tau_rule, recipe.eval.tau_threshold)
                curves = [(_curve_label(wd.root, recipe), sweep, tau)]
                if res is not None:
                    curves.append((_curve_label(other.root, other_recipe), res["b"]["sweep"], res["b"]["tau"]))
                plot_frontier(curves, Path(args.plot), len(recipe.validation_seeds()))
            return 0
        tau = args.tau
        if tau is None:
            tau = json.loads(wd.results.read_text())["tau"]["value"] if wd.results.is_file() else None
        if tau is None:
            raise ValueError("the run has no eval/results.json to take tau from: give --tau")
        result = compare(
            wd.root,
            recipe,
            [m.strip() for m in args.methods.split(",") if m.strip()],
            tau,
            args.scenes,
            progress=not args.no_progress,
        )
    except (ConfigError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(compare_text(result))
    if args.replay:
        try:
            result["replay"] = replay_pushes(wd.root, recipe, result, progress=not args.no_progress)
        except (ConfigError, ValueError, FileNotFoundError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print()
        print(replay_text(result["replay"]))
    if args.json:
        files_lib.write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
