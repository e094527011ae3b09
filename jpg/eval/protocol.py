"""The protocol of Table I (:class:`jpg.recipe.SeedBlocks`): each gated method is swept over
``eval.sweep_taus`` on the validation scenes and gets its own tau by the rule
``eval.tau_rule`` (ours' is the table's ``tau``); then every method of ``eval.methods``
runs once on the test scenes, a gated one at its own tau and, for comparison, at ours'.
Comparisons of methods, or of two runs, are made on validation scenes only.

Metrics (:func:`jpg.eval.stats.metrics`): GSR = successful grasps / grasp attempts; TCR =
episodes ending with the target grasped / episodes; APC = mean pushes per episode; PSR =
pushes after which P (the same GSP for every method) rose / pushes. 95% intervals: Wilson
for the rates, a percentile bootstrap (2,000 resamples, fixed seed) for APC. Ours against
each other method, paired by scene: the difference in TCR with a bootstrap interval over
scenes and the exact McNemar p-value (:func:`jpg.eval.stats.paired_tcr`); over several
training seeds, a two-level bootstrap and a sign-flip test (:func:`jpg.eval.stats.paired_scenes`).
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
from pathlib import Path

import numpy as np

from jpg.eval import ledger
from jpg.eval import methods as methods_lib
from jpg.eval.episodes import Job, Worker, provenance, run_jobs, runs_of, sweep_jobs, sweep_taus
from jpg.eval.methods import REFERENCE
from jpg.eval.results import Results
from jpg.eval.stats import (
    across_seeds,
    at_grasp,
    matched_apc_gap,
    mean_table,
    metrics,
    paired_scenes,
    paired_tcr,
    psr_by_p,
    retry_metrics,
    seeds_scenes_ci,
    wilson,
)
from jpg.executor import Executor
from jpg.recipe import TAU_RULES, Recipe, check_methods, check_seeds
from jpg.workdir import PROJECT_ROOT

PAPER = {  # the paper's Table I, as reported there (its baseline: height heuristic + SAC without GSP)
    "ours": {"gsr": 0.88, "tcr": 0.81, "apc": 1.9, "psr": 0.86},
    "baseline": {"gsr": 0.56, "tcr": 0.44, "apc": 5.0, "psr": 0.58},
}


def choose_tau(sweep: list[dict], rule: str, fixed: float) -> float:
    """The tau a rule picks from a validation sweep (``[{"tau", "tcr", "apc"}, ...]``):
    ``fixed``: ``fixed``; ``max_tcr``: the highest TCR, ties going to fewer pushes, then to
    the lower tau; ``max_tcr_1se``: the fewest pushes (then the lower tau) among the taus
    whose TCR is within one standard error of the highest. That error is a heuristic: the
    binomial one of the highest TCR over the sweep's ``episodes`` (validation scenes times
    training seeds, pooled as if independent), with two successes and two failures added
    (Agresti-Coull) so that it stays positive at a TCR of 0 or 1. Neighbouring taus run the
    same scenes with the same policy, so their difference is less noisy than that; the rule
    leans to fewer pushes. ``max_tcr_1se_scenes``: the same, with the error over the
    sweep's ``scenes`` (validation scenes, however many training seeds): the same window for
    every method at the same TCR. Pooling the seeds' episodes gives a trained method (three
    seeds) a window sqrt(3) narrower than an untrained one's, and so a higher tau."""
    if rule == "fixed" or not sweep:
        return fixed
    if rule == "max_tcr":
        return min(sweep, key=lambda q: (-q["tcr"], q["apc"], q["tau"]))["tau"]
    if rule in ("max_tcr_1se", "max_tcr_1se_scenes"):
        key = "episodes" if rule == "max_tcr_1se" else "scenes"
        if any(key not in q for q in sweep):
            raise ValueError(f"tau rule {rule!r} needs each sweep point's {key!r} (a sweep from older code lacks it)")
        best = max(sweep, key=lambda q: q["tcr"])
        n = best[key]
        p = (best["tcr"] * n + 2.0) / (n + 4.0)
        se = math.sqrt(p * (1.0 - p) / n)
        near = [q for q in sweep if q["tcr"] >= best["tcr"] - se - 1e-12]
        return min(near, key=lambda q: (q["apc"], q["tau"]))["tau"]
    raise ValueError(f"unknown tau rule {rule!r}; expected one of {', '.join(TAU_RULES)}")


def _jobs(recipe: Recipe, method: str, seeds: list[int], tau: float, budget: int | None = None) -> list[Job]:
    budget = recipe.eval.pushes(method) if budget is None else budget
    return [Job(r, s, tau, budget) for r in runs_of(recipe, method) for s in seeds]


def _tau_of(tau: float | dict, method: str) -> float:
    return tau[method] if isinstance(tau, dict) else tau


def validation_sweep(
    workdir: Path, recipe: Recipe, progress: bool = True, executor: Executor | None = None, method: str = REFERENCE
) -> list:
    """A gated ``method`` (default ``ours``) on the validation scenes at every tau of
    ``eval.sweep_taus`` (and ``eval.tau_threshold``): ``[{"tau", "tcr", "apc", "gsr", "ci",
    "per_seed_tcr", "episodes"}]``, the figures averaged over the training seeds' policies
    (``episodes``: scenes times seeds). Tau is chosen on it; the test scenes are not touched."""
    return _sweep(workdir, recipe, progress, executor, method)[0]


def _sweep(
    workdir: Path, recipe: Recipe, progress: bool, executor: Executor | None, method: str = REFERENCE
) -> tuple[list, dict]:
    """:func:`validation_sweep` and its episode records (:func:`run_jobs`' dict)."""
    return _sweeps(workdir, recipe, [method], progress, executor)[method]


def _sweeps(workdir: Path, recipe: Recipe, methods: list[str], progress: bool, executor) -> dict:
    """``{method: (sweep, records)}`` for gated methods, their episodes run in one batch."""
    cfg = recipe.eval
    val_seeds = recipe.validation_seeds()
    if not val_seeds:
        return {m: ([], {}) for m in methods}
    taus = sweep_taus(recipe)
    recs = run_jobs(workdir, recipe, sweep_jobs(recipe, methods), progress, executor)
    out = {}
    for m in methods:
        runs, budget, sweep = _distinct(m, runs_of(recipe, m)), cfg.pushes(m), []
        for t in taus:
            per = [metrics([recs[Job(r, s, t, budget)] for s in val_seeds], gated=True) for r in runs]
            point = {k: float(np.mean([q[k] for q in per])) for k in ("tcr", "apc", "gsr")}
            sweep.append(
                {
                    "tau": t,
                    **point,
                    "ci": per[0]["ci"] if len(per) == 1 else None,
                    "per_seed_tcr": [q["tcr"] for q in per],
                    "episodes": len(val_seeds) * len(runs),
                    "scenes": len(val_seeds),
                }
            )
        out[m] = (sweep, recs)
    return out


def seed_tables(
    workdir: Path,
    recipe: Recipe,
    methods: list[str],
    seeds: list[int],
    tau: float | dict[str, float],
    reference: str,
    progress: bool = True,
    executor: Executor | None = None,
) -> list[dict]:
    """Run every method's episodes on ``seeds`` at ``tau`` (one for all, or ``{method: tau}``;
    cached, :func:`run_jobs`) and make one table per training seed: each method's metrics
    (its k-th run's episodes) and ``reference`` against every other method, paired by scene
    (none when ``reference`` is not among them)."""
    return _seed_tables(workdir, recipe, methods, seeds, tau, reference, progress, executor)[0]


def _seed_tables(workdir, recipe, methods, seeds, tau, reference, progress, executor) -> tuple[list[dict], dict]:
    """:func:`seed_tables` and the episodes behind them, ``{method: [per training seed: [per scene]]}``."""
    jobs = [j for m in methods for j in _jobs(recipe, m, seeds, _tau_of(tau, m))]
    recs = run_jobs(workdir, recipe, list(dict.fromkeys(jobs)), progress, executor)
    out, by_method = [], {m: [] for m in methods}
    for k, seed in enumerate(recipe.training_seeds):
        eps = {}
        for m in methods:
            run, budget = runs_of(recipe, m)[k], recipe.eval.pushes(m)
            eps[m] = [recs[Job(run, s, _tau_of(tau, m), budget)] for s in seeds]
            by_method[m].append(eps[m])
        ref = eps.get(reference)
        paired = {m: paired_tcr(ref, e) for m, e in eps.items() if m != reference} if ref is not None else {}
        tables = {m: metrics(e, methods_lib.get(m).gated) for m, e in eps.items()}
        out.append({"training_seed": seed, "methods": tables, "paired": paired})
    return out, by_method


def _distinct(method: str, per_seed: list) -> list:
    """A method without a trained policy ran the same episodes for every training seed: once."""
    return per_seed if methods_lib.get(method).policy else per_seed[:1]


def strata(episodes: dict[str, list[list[dict]]], tau: float) -> dict:
    """Where the methods differ. TCR per method on the scenes whose first P (the same for
    every method: the GSP on the scene as reset) is below ``tau`` (ours'), where a gated
    method pushes, and on the others; and by terciles of the target's visible share at the
    start (``visible``: :meth:`jpg.sim.env.PushGraspEnv.target_visibility`, the same for
    every method). The targets seen whole (share 1: most of them) are one stratum,
    ``whole``; the terciles ``low``, ``mid`` and ``high`` split the partly hidden ones, their
    ``edges`` being that share's quantiles over those scenes (with the ties at 1 among them,
    terciles over every scene would merge). ``{"below_tau": {"scenes", method: tcr},
    "at_or_above_tau": ..., "visible_terciles": {"edges", "low", "mid", "high", "whole"}}``,
    each TCR over the method's training seeds' episodes."""
    first = next(iter(episodes.values()))[0]

    def row(idx):
        out = {"scenes": len(idx)}
        for m, per_seed in episodes.items():
            eps = [seed_eps[i] for seed_eps in _distinct(m, per_seed) for i in idx]
            out[m] = float(np.mean([e["grasp_success"] for e in eps])) if eps else math.nan
        return out

    out = {
        "below_tau": row([i for i, e in enumerate(first) if e["p"][0] < tau]),
        "at_or_above_tau": row([i for i, e in enumerate(first) if e["p"][0] >= tau]),
    }
    if first and all("visible" in e for e in first):  # records of older code lack it
        vis = np.array([e["visible"] for e in first], float)
        whole = vis >= 1.0 - 1e-9  # most targets are fully seen: their ties would merge the terciles
        part = vis[~whole]
        lo, hi = (float(q) for q in np.quantile(part, [1 / 3, 2 / 3])) if len(part) else (math.nan, math.nan)
        out["visible_terciles"] = {
            "edges": [lo, hi],
            "low": row([i for i, v in enumerate(vis) if not whole[i] and v <= lo]),
            "mid": row([i for i, v in enumerate(vis) if not whole[i] and lo < v <= hi]),
            "high": row([i for i, v in enumerate(vis) if not whole[i] and v > hi]),
            "whole": row([i for i in range(len(vis)) if whole[i]]),
        }
    return out


def models_of(workdir: Path, recipe: Recipe, methods) -> dict:
    """``{"run", "ae", "gsp", "policies": {run: sha256}}``: the sha256 of every checkpoint
    payload a table used (the test ledger's ``models``; ``run``: the workdir's name)."""
    runs = {r for m in methods for r in runs_of(recipe, m)}
    prov = provenance(workdir, recipe, runs)
    any_run = next(iter(prov.values()))
    policies = {r.sac_run: prov[r.name]["policy"] for r in sorted(runs, key=lambda r: r.name) if r.sac_run}
    return {"run": Path(workdir).name, "ae": any_run["ae"], "gsp": any_run["gsp"], "policies": policies}


def commit() -> str | None:
    """The checkout's commit (with ``+changes`` when jpg/ differs from it), or None outside git."""
    try:
        head = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "status", "--porcelain", "--", "jpg"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")
    except (OSError, subprocess.TimeoutExpired):
        return None


def evaluate(workdir: Path, recipe: Recipe, progress: bool = True, executor: Executor | None = None) -> dict:
    """Choose each gated method's tau on the validation scenes, then run every method once
    on the test scenes; returns :class:`jpg.eval.results.Results` (results.json's record).

    Every gated method is swept over the same taus on the validation scenes (``frontier``)
    and gets its own tau by the recipe's rule (``tau_per_method``); ``tau`` is ours'.
    ``methods`` and ``paired`` show each method at its own tau, ``at_ours_tau`` the other
    gated methods at ours' tau (where ours' sweep alone would have put them). With several
    training seeds, tau is chosen on the validation TCR averaged over the seeds' policies;
    each seed's table is in ``per_seed``; ``methods`` are then the means over seeds, each
    with a 95% interval from a two-level bootstrap (seeds, then scenes; ``across``: the
    t-interval across seeds with the scenes fixed), and ``paired`` the mean difference with an interval
    and a p-value over seeds and scenes (``ci_scenes``, ``p_scenes``). ``budgets`` holds the
    gated methods at other push budgets on the validation scenes, ``cases`` every method on
    the hand-built scenes of :mod:`jpg.eval.cases`.
    """
    cfg = recipe.eval
    check_methods(recipe)
    check_seeds(recipe, workdir, require_sac=any(methods_lib.get(m).policy for m in cfg.methods))
    val_seeds, test_seeds = recipe.validation_seeds(), recipe.test_seeds()
    gated = [m for m in cfg.methods if methods_lib.get(m).gated]
    swept = _sweeps(workdir, recipe, gated, progress, executor)
    sweeps = {m: sw for m, (sw, _) in swept.items()}
    own = {m: choose_tau(sw, cfg.tau_rule, cfg.tau_threshold) for m, sw in sweeps.items()}
    tau = own.get(REFERENCE, choose_tau([], "fixed", cfg.tau_threshold))
    taus = {m: own.get(m, tau) for m in cfg.methods}  # an ungated method never stops at tau: ours' for its record
    models = models_of(workdir, recipe, cfg.methods)
    scenes = [test_seeds[0], test_seeds[-1]]
    with ledger.test_look(workdir, models, f"train/{recipe.name}.toml", scenes, cfg.look) as look:
        per_seed, eps = _seed_tables(
            workdir, recipe, list(cfg.methods), test_seeds, taus, REFERENCE, progress, executor
        )
        table, paired = _aggregate(per_seed, eps, cfg.methods)
        others = [m for m in gated if m != REFERENCE]
        at_ours = {}
        if REFERENCE in cfg.methods and others:
            both = [REFERENCE, *others]
            per_ours, eps_ours = _seed_tables(workdir, recipe, both, test_seeds, tau, REFERENCE, progress, executor)
            t_ours, p_ours = _aggregate(per_ours, eps_ours, both)
            at_ours = {"tau": tau, "methods": {m: t_ours[m] for m in others}, "paired": p_ours}
        rules = [r for r in TAU_RULES if r != "fixed"]
        choices = {m: {r: choose_tau(sw, r, cfg.tau_threshold) for r in rules} for m, sw in sweeps.items()}
        results = {
            "filmstrip": filmstrip_episode(workdir, recipe, eps.get(REFERENCE, []), tau),
            "methods": table,
            "per_seed": per_seed,
            "training_seeds": list(recipe.training_seeds),
            "seeds": test_seeds,
            "seed_blocks": recipe.seeds.as_dict(),
            "validation_seeds": [val_seeds[0], val_seeds[-1]] if val_seeds else [],
            "tau": {
                "value": tau,
                "rule": cfg.tau_rule,
                "validation_scenes": len(val_seeds),
                "sweep": sweeps.get(REFERENCE, []),
            },
            "tau_per_method": {m: {"value": v, "rule": cfg.tau_rule} for m, v in own.items()},
            "frontier": {
                m: [{"tau": q["tau"], "tcr": q["tcr"], "apc": q["apc"], "n": q["episodes"]} for q in sw]
                for m, sw in sweeps.items()
            },
            "at_ours_tau": at_ours,
            "tau_choices": choices,
            "at_max_tcr": _at_max_tcr(workdir, recipe, gated, choices, test_seeds, progress, executor),
            "frontier_gap": frontier_gaps(recipe, {m: recs for m, (_, recs) in swept.items()}, tau),
            "psr_by_p": {m: psr_by_p([e for per in _distinct(m, eps[m]) for e in per]) for m in cfg.methods},
            "retry": retry_table(workdir, recipe, taus, test_seeds, progress, executor),
            "paired": paired,
            "max_pushes": cfg.max_pushes,
            "gated_max_pushes": cfg.pushes(REFERENCE),
            "budgets": _budgets(workdir, recipe, gated, own, progress, executor),
            "paper": PAPER,
            # a method without a trained policy has the same episodes for every seed: counted once
            "at_grasp": {m: at_grasp([e for per in _distinct(m, eps[m]) for e in per]) for m in cfg.methods},
            "strata": strata(eps, tau),
            "cases": cases_table(workdir, recipe, taus, progress, executor),
            "models": models,
            "privileged": [m for m in cfg.methods if methods_lib.get(m).privileged],  # they read the simulator
            "commit": commit(),
            "episodes_digest": episodes_digest(eps),
        }
        out = Results(**results)
        look["results"] = out.to_json()
    out.ledger = look["recorded"]  # what the test ledger made of this look (not in the digest it records)
    return out


def filmstrip_episode(workdir: Path, recipe: Recipe, ours: list[list[dict]], tau: float) -> dict | None:
    """The paper's Fig. 5: ours' episode on the first test scene where it pushed (of its
    first training seed's, among Table I's own episodes), played again with its frames (the
    observations before each push and around the grasp); None if ours never pushed."""
    first = next((e for e in (ours[0] if ours else []) if e["pushes"] >= 1), None)
    if first is None:
        return None
    worker = Worker(workdir, recipe)
    try:
        return worker.episode(runs_of(recipe, REFERENCE)[0], first["seed"], tau, recipe.eval.pushes(REFERENCE), True)
    finally:
        worker.close()


def episodes_digest(eps: dict[str, list[list[dict]]]) -> str:
    """A sha256 of Table I's test episodes (each method's, per training seed and scene: its
    scene, tau, P after every push, push points and outcome). The pipeline is
    deterministic, so a rerun of the same models on the same scenes, on one machine, gives
    the same digest: the test ledger tells a reproduction from a new look by it."""
    keys = ("method", "seed", "tau", "p", "points", "grasp_success")
    body = {m: [[{k: e[k] for k in keys} for e in per] for per in per_seed] for m, per_seed in sorted(eps.items())}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def cases_table(workdir: Path, recipe: Recipe, taus: dict, progress: bool = True, executor=None) -> dict:
    """``{case: {method: {"tcr", "ci", "n", "paired"}}}``: every method of ``eval.methods``
    on ``eval.case_variants`` variants of each hand-built case in ``eval.cases``
    (:mod:`jpg.eval.cases`), at its tau in ``taus`` and its budget; a trained method over its
    training seeds' policies.
    ``ci`` is the Wilson interval over the episodes; ``paired`` (every method but ours) is
    ours against it on the same variants (:func:`jpg.eval.stats.paired_scenes`: ``diff``,
    ``ci_scenes``, ``p_scenes``, the variants standing for scenes)."""
    cfg = recipe.eval
    variants = cfg.case_variant_ids()
    if not variants or not cfg.cases:
        return {}
    jobs = {
        (c, m): [[Job(r, k, taus[m], cfg.pushes(m), c) for k in variants] for r in runs_of(recipe, m)]
        for c in cfg.cases
        for m in cfg.methods
    }
    flat = [j for per in jobs.values() for js in per for j in js]
    recs = run_jobs(workdir, recipe, list(dict.fromkeys(flat)), progress, executor)
    out: dict = {c: {} for c in cfg.cases}
    episodes = {key: [[recs[j] for j in js] for js in per] for key, per in jobs.items()}
    for (c, m), eps in episodes.items():
        distinct = [e for js in _distinct(m, eps) for e in js]
        k = sum(e["grasp_success"] for e in distinct)
        out[c][m] = {"tcr": k / len(distinct), "ci": wilson(k, len(distinct)), "n": len(distinct)}
        if m != REFERENCE and (c, REFERENCE) in episodes:
            both = paired_scenes(episodes[(c, REFERENCE)], eps)
            out[c][m]["paired"] = {k: both[k] for k in ("diff", "ci_scenes", "p_scenes", "n_scenes", "n_seeds")}
    return out


def _sweep_arrays(recipe: Recipe, method: str, recs: dict) -> dict:
    """A gated method's validation sweep as arrays: ``{"taus", "success", "pushes"}``, the
    last two ``(taus, runs, scenes)`` (:func:`jpg.eval.stats.matched_apc_gap`'s input)."""
    cfg = recipe.eval
    taus = sweep_taus(recipe)
    runs, seeds, budget = _distinct(method, runs_of(recipe, method)), recipe.validation_seeds(), cfg.pushes(method)

    def arr(key):
        return np.array([[[float(recs[Job(r, s, t, budget)][key]) for s in seeds] for r in runs] for t in taus])

    return {"taus": taus, "success": arr("grasp_success"), "pushes": arr("pushes")}


def frontier_gaps(recipe: Recipe, records: dict[str, dict], tau: float) -> dict:
    """``{method: matched_apc_gap}``: ours at ``tau`` against every other gated method's
    validation frontier at ours' APC (``records``: each gated method's sweep episodes)."""
    if REFERENCE not in records or not recipe.validation_seeds():
        return {}
    ours = _sweep_arrays(recipe, REFERENCE, records[REFERENCE])
    return {
        m: matched_apc_gap(ours, _sweep_arrays(recipe, m, recs), tau) for m, recs in records.items() if m != REFERENCE
    }


def _at_max_tcr(workdir, recipe: Recipe, gated: list[str], choices: dict, seeds, progress, executor) -> dict:
    """Every gated method at its own ``max_tcr`` tau (each at its best point) on the test
    scenes: ``{"taus", "methods", "paired"}``, ours (at its own max-TCR tau) against each."""
    if not gated or not seeds:
        return {}
    taus = {m: choices[m]["max_tcr"] for m in gated}
    ref = REFERENCE if REFERENCE in gated else gated[0]
    per_seed, eps = _seed_tables(workdir, recipe, gated, seeds, taus, ref, progress, executor)
    table, paired = _aggregate(per_seed, eps, gated)
    return {"taus": taus, "methods": table, "paired": paired}


def retry_table(workdir, recipe: Recipe, taus: dict, seeds: list[int], progress=True, executor=None) -> dict:
    """The retry protocol beside the one-grasp table (:meth:`jpg.eval.episodes.Worker.episode`
    with ``actions``): every method of ``eval.methods`` at its tau in ``taus`` on the test
    ``seeds`` and on the hand-built cases' variants, a missed grasp followed by more pushes
    and grasps until the target is lifted or ``eval.retry_actions`` actions are spent.
    ``{"actions", "methods": {method: retry_metrics}, "cases": {case: {method: ...}}}``, a
    trained method's figures over its training seeds' episodes pooled."""
    cfg = recipe.eval
    n = cfg.retry_actions
    if not n:
        return {}
    where = [(None, s) for s in seeds] + [(c, k) for c in cfg.cases for k in cfg.case_variant_ids()]
    jobs = {
        m: [Job(r, s, taus[m], cfg.pushes(m), c, n) for r in _distinct(m, runs_of(recipe, m)) for c, s in where]
        for m in cfg.methods
    }
    recs = run_jobs(workdir, recipe, [j for js in jobs.values() for j in js], progress, executor)
    out: dict = {"actions": n, "methods": {}, "cases": {c: {} for c in cfg.cases} if cfg.case_variants else {}}
    for m, js in jobs.items():
        out["methods"][m] = retry_metrics([recs[j] for j in js if j.case is None])
        for c in out["cases"]:
            out["cases"][c][m] = retry_metrics([recs[j] for j in js if j.case == c])
    return out


def _aggregate(per_seed: list[dict], eps: dict, methods) -> tuple[dict, dict]:
    """Table I's ``methods`` and ``paired`` from the per-seed tables (one seed: its table)."""
    if len(per_seed) == 1:
        return per_seed[0]["methods"], per_seed[0]["paired"]
    # a trained policy: the mean over its seeds, its ``ci`` from a two-level bootstrap
    # (seeds, then scenes) and ``across`` the t-intervals across seeds with the scenes fixed;
    # a method without a training seed ran the same episodes for every seed: its one table
    table = {}
    for m in methods:
        if methods_lib.get(m).policy:
            table[m] = mean_table([t["methods"][m] for t in per_seed])
            table[m]["ci"] = seeds_scenes_ci(eps[m])
        else:
            table[m] = per_seed[0]["methods"][m]
    paired = {}
    for m in per_seed[0]["paired"]:
        both = paired_scenes(eps[REFERENCE], eps[m])  # seeds and scenes: the interval includes the scenes
        paired[m] = {
            "diff": float(np.mean([t["paired"][m]["diff"] for t in per_seed])),
            "ci_scenes": both["ci_scenes"],
            "p_scenes": both["p_scenes"],
            "ci_across_seeds": across_seeds([t["paired"][m]["diff"] for t in per_seed])["ci"],  # t, scenes fixed
            "max_seed_mcnemar_p": max(t["paired"][m]["mcnemar_p"] for t in per_seed),
            "n": sum(t["paired"][m]["n"] for t in per_seed),
            "ours_only_summed": sum(t["paired"][m]["ours_only"] for t in per_seed),
            "other_only_summed": sum(t["paired"][m]["other_only"] for t in per_seed),
        }
    return table, paired


def _budgets(workdir: Path, recipe: Recipe, gated: list[str], taus: dict, progress, executor) -> dict:
    """``{budget: {method: {"tau", "tcr", "apc", "n"}}}``: each gated method at its own tau with
    each push budget of ``eval.budgets``, on the validation scenes (a diagnostic of the
    operating point: does a method catch up with more pushes?)."""
    seeds = recipe.validation_seeds()
    budgets = recipe.eval.budgets
    if not (seeds and budgets and gated):
        return {}
    jobs = [j for b in budgets for m in gated for j in _jobs(recipe, m, seeds, taus[m], b)]
    recs = run_jobs(workdir, recipe, list(dict.fromkeys(jobs)), progress, executor)
    out = {}
    for b in budgets:
        row = {}
        for m in gated:
            runs = _distinct(m, runs_of(recipe, m))
            per = [metrics([recs[Job(r, s, taus[m], b)] for s in seeds], gated=True) for r in runs]
            row[m] = {
                "tau": taus[m],
                "tcr": float(np.mean([q["tcr"] for q in per])),
                "apc": float(np.mean([q["apc"] for q in per])),
                "n": len(seeds) * len(per),
            }
        out[str(b)] = row
    return out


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
    table and the first against every other, paired by scene for each training seed
    (``per_seed``) and over the seeds and scenes together (``paired``:
    :func:`jpg.eval.stats.paired_scenes`). This is where a choice
    between methods (``ours`` or a plugin's, say) is made before Table I."""
    known = methods_lib.names()
    if not methods:
        raise ValueError(f"--methods names no method; expected one or more of {', '.join(known)}")
    if not (isinstance(tau, (int, float)) and math.isfinite(tau) and 0.0 <= tau <= 1.0):
        raise ValueError(f"--tau must be a number in [0, 1], got {tau}")
    for m in methods:
        if m not in known:
            raise ValueError(
                f"unknown method {m!r}; expected one of {', '.join(known)} (a method, not a run: each runs once per "
                "training seed of the recipe; a plugin's method needs --plugin)"
            )
    if scenes is not None and scenes < 1:
        raise ValueError(f"--scenes must be at least 1, got {scenes}")
    first, last = recipe.seeds.validation
    seeds = recipe.validation_seeds() if scenes is None else list(range(first, min(first + scenes, last + 1)))
    if not seeds:
        raise ValueError("no validation scenes: eval.validation_scenes is 0; give --scenes N")
    check_seeds(recipe, workdir, require_sac=any(methods_lib.get(m).policy for m in methods))
    per_seed, eps = _seed_tables(workdir, recipe, methods, seeds, tau, methods[0], progress, executor)
    over = {m: paired_scenes(eps[methods[0]], eps[m]) for m in methods[1:]}  # seeds and scenes together
    return {
        "scenes": [seeds[0], seeds[-1]],
        "block": "validation",
        "tau": tau,
        "reference": methods[0],
        "max_pushes": recipe.eval.max_pushes,
        "gated_max_pushes": recipe.eval.pushes(REFERENCE),
        "runs": {m: [r.name for r in runs_of(recipe, m)] for m in methods},
        "per_seed": per_seed,
        "paired": over,
    }


def compare_runs(
    a: Path, recipe_a: Recipe, b: Path, recipe_b: Recipe, progress: bool = True, executor: Executor | None = None
) -> dict:
    """Ours of run ``a`` against ours of run ``b`` (two workdirs: a variant and its baseline)
    on the same validation scenes, each at the tau its own rule picks from its own
    validation sweep (:func:`validation_sweep`), paired by scene for each training seed,
    and the mean difference over the seeds with its t-interval across them (scenes fixed)
    and, since 2026-12-22, ``ci_scenes`` and ``p_scenes`` over seeds and scenes
    (:func:`jpg.eval.stats.paired_scenes`). The test scenes are not touched."""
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
        budget = r.eval.pushes(REFERENCE)
        eps = [[recs[Job(run, s, tau, budget)] for s in seeds] for run in runs_of(r, REFERENCE)]
        side[name] = {"workdir": str(wd), "tau": tau, "gated_max_pushes": budget, "sweep": sweep, "episodes": eps}
    per_seed = [paired_tcr(x, y) for x, y in zip(side["a"]["episodes"], side["b"]["episodes"])]
    diffs = [d["diff"] for d in per_seed]
    both = paired_scenes(side["a"]["episodes"], side["b"]["episodes"])  # seeds and scenes
    return {
        "block": "validation",
        "scenes": [seeds[0], seeds[-1]],
        **{k: {kk: v for kk, v in side[k].items() if kk != "episodes"} for k in ("a", "b")},
        "tcr": {k: [metrics(e)["tcr"] for e in side[k]["episodes"]] for k in ("a", "b")},
        "per_seed": per_seed,
        "diff": float(np.mean(diffs)),
        "ci_across_seeds": across_seeds(diffs)["ci"],
        "ci_scenes": both["ci_scenes"],
        "p_scenes": both["p_scenes"],
    }
