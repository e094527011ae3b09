"""The protocol of Table I (:class:`jpg.recipe.SeedBlocks`): tau is chosen on the
validation scenes (a sweep of ``ours`` over ``eval.sweep_taus``, the rule
``eval.tau_rule``); then every method of ``eval.methods`` runs once on the test scenes
with that tau. Comparisons of methods, or of two runs, are made on validation scenes only.

Metrics (:func:`jpg.eval.stats.metrics`): GSR = successful grasps / grasp attempts; TCR =
episodes ending with the target grasped / episodes; APC = mean pushes per episode; PSR =
pushes after which P (the same GSP for every method) rose / pushes. 95% intervals: Wilson
for the rates, a percentile bootstrap (2,000 resamples, fixed seed) for APC. Ours against
each other method, paired by scene: the difference in TCR with a bootstrap interval over
scenes and the exact McNemar p-value (:func:`jpg.eval.stats.paired_tcr`).
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np

from jpg.eval import methods as methods_lib
from jpg.eval.episodes import Job, provenance, run_jobs, runs_of
from jpg.eval.stats import across_seeds, at_grasp, mean_table, metrics, paired_scenes, paired_tcr
from jpg.executor import Executor
from jpg.recipe import TAU_RULES, Recipe, check_seeds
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
    leans to fewer pushes."""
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


def _jobs(recipe: Recipe, method: str, seeds: list[int], tau: float) -> list[Job]:
    budget = recipe.eval.pushes(method)
    return [Job(r, s, tau, budget) for r in runs_of(recipe, method) for s in seeds]


def validation_sweep(workdir: Path, recipe: Recipe, progress: bool = True, executor: Executor | None = None) -> list:
    """``ours`` on the validation scenes at every tau of ``eval.sweep_taus`` (and
    ``eval.tau_threshold``): ``[{"tau", "tcr", "apc", "gsr", "ci", "per_seed_tcr",
    "episodes"}]``, the figures averaged over the training seeds' policies (``episodes``:
    scenes times seeds). Tau is chosen on it; the test scenes are not touched."""
    return _sweep(workdir, recipe, progress, executor)[0]


def _sweep(workdir: Path, recipe: Recipe, progress: bool, executor: Executor | None) -> tuple[list, dict]:
    """:func:`validation_sweep` and its episode records (:func:`run_jobs`' dict)."""
    cfg = recipe.eval
    val_seeds = recipe.validation_seeds()
    if not val_seeds:
        return [], {}
    taus = sorted(set(cfg.sweep_taus) | {cfg.tau_threshold})
    runs = runs_of(recipe, "ours")
    budget = cfg.pushes("ours")
    recs = run_jobs(
        workdir, recipe, [Job(r, s, t, budget) for r in runs for t in taus for s in val_seeds], progress, executor
    )
    sweep = []
    for t in taus:
        per = [metrics([recs[Job(r, s, t, budget)] for s in val_seeds], gated=True) for r in runs]
        point = {k: float(np.mean([m[k] for m in per])) for k in ("tcr", "apc", "gsr")}
        sweep.append(
            {
                "tau": t,
                **point,
                "ci": per[0]["ci"] if len(per) == 1 else None,
                "per_seed_tcr": [m["tcr"] for m in per],
                "episodes": len(val_seeds) * len(runs),
            }
        )
    return sweep, recs


def seed_tables(
    workdir: Path,
    recipe: Recipe,
    methods: list[str],
    seeds: list[int],
    tau: float,
    reference: str,
    progress: bool = True,
    executor: Executor | None = None,
) -> list[dict]:
    """Run every method's episodes on ``seeds`` at ``tau`` (cached, :func:`run_jobs`) and make
    one table per training seed: each method's metrics (its k-th run's episodes) and
    ``reference`` against every other method, paired by scene (none when ``reference`` is
    not among them)."""
    return _seed_tables(workdir, recipe, methods, seeds, tau, reference, progress, executor)[0]


def _seed_tables(workdir, recipe, methods, seeds, tau, reference, progress, executor) -> tuple[list[dict], dict]:
    """:func:`seed_tables` and the episodes behind them, ``{method: [per training seed: [per scene]]}``."""
    jobs = [j for m in methods for j in _jobs(recipe, m, seeds, tau)]
    recs = run_jobs(workdir, recipe, list(dict.fromkeys(jobs)), progress, executor)
    out, by_method = [], {m: [] for m in methods}
    for k, seed in enumerate(recipe.training_seeds):
        eps = {}
        for m in methods:
            run, budget = runs_of(recipe, m)[k], recipe.eval.pushes(m)
            eps[m] = [recs[Job(run, s, tau, budget)] for s in seeds]
            by_method[m].append(eps[m])
        ref = eps.get(reference)
        paired = {m: paired_tcr(ref, e) for m, e in eps.items() if m != reference} if ref is not None else {}
        tables = {m: metrics(e, methods_lib.get(m).gated) for m, e in eps.items()}
        out.append({"training_seed": seed, "methods": tables, "paired": paired})
    return out, by_method


def _distinct(method: str, per_seed: list[list[dict]]) -> list[list[dict]]:
    return per_seed if methods_lib.get(method).policy else per_seed[:1]


def strata(episodes: dict[str, list[list[dict]]], tau: float) -> dict:
    """Where the methods can differ at all: TCR per method on the scenes whose first P (the
    same for every method: the GSP on the scene as reset) is below ``tau``, where a gated
    method pushes, and on the others. ``{"below_tau": {"scenes", method: tcr}, "at_or_above_tau": ...}``,
    each method's TCR over its training seeds' episodes of those scenes."""
    first = next(iter(episodes.values()))[0]
    low = [i for i, e in enumerate(first) if e["p"][0] < tau]
    high = [i for i, e in enumerate(first) if e["p"][0] >= tau]
    out = {}
    for name, idx in (("below_tau", low), ("at_or_above_tau", high)):
        row = {"scenes": len(idx)}
        for m, per_seed in episodes.items():
            eps = [seed_eps[i] for seed_eps in _distinct(m, per_seed) for i in idx]
            row[m] = float(np.mean([e["grasp_success"] for e in eps])) if eps else math.nan
        out[name] = row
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
    """Choose tau on the validation scenes, then run every method once on the test scenes;
    returns results.json's dict.

    With several training seeds, tau is chosen on the validation TCR averaged over the
    seeds' policies; each seed's table is in ``per_seed``; ``methods`` and ``paired``
    are then the means over seeds, each with a 95% t-interval across seeds (``across``),
    and ``paired[m]["mcnemar_p"]`` is the largest of the seeds' p-values.
    """
    cfg = recipe.eval
    check_seeds(recipe, workdir, require_sac=any(methods_lib.get(m).policy for m in cfg.methods))
    val_seeds, test_seeds = recipe.validation_seeds(), recipe.test_seeds()
    sweep = validation_sweep(workdir, recipe, progress, executor) if "ours" in cfg.methods else []
    tau = choose_tau(sweep, cfg.tau_rule, cfg.tau_threshold)
    per_seed, eps = _seed_tables(workdir, recipe, list(cfg.methods), test_seeds, tau, "ours", progress, executor)
    if len(per_seed) == 1:
        table, paired = per_seed[0]["methods"], per_seed[0]["paired"]
    else:
        # a trained policy: the mean over its seeds with a t-interval across them; a method
        # without a training seed ran the same episodes for every seed: its one table
        table = {
            m: mean_table([t["methods"][m] for t in per_seed])
            if methods_lib.get(m).policy
            else per_seed[0]["methods"][m]
            for m in cfg.methods
        }
        paired = {}
        for m in per_seed[0]["paired"]:
            both = paired_scenes(eps["ours"], eps[m])  # seeds and scenes: the interval includes the scenes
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
    return {
        "methods": table,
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
        # a method without a trained policy has the same episodes for every seed: counted once
        "at_grasp": {m: at_grasp([e for per in _distinct(m, eps[m]) for e in per]) for m in cfg.methods},
        "strata": strata(eps, tau),
        "models": models_of(workdir, recipe, cfg.methods),
        "commit": commit(),
    }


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
    per_seed = seed_tables(workdir, recipe, methods, seeds, tau, methods[0], progress, executor)
    return {
        "scenes": [seeds[0], seeds[-1]],
        "block": "validation",
        "tau": tau,
        "reference": methods[0],
        "max_pushes": recipe.eval.max_pushes,
        "gated_max_pushes": recipe.eval.pushes("ours"),
        "runs": {m: [r.name for r in runs_of(recipe, m)] for m in methods},
        "per_seed": per_seed,
    }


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
        budget = r.eval.pushes("ours")
        eps = [[recs[Job(run, s, tau, budget)] for s in seeds] for run in runs_of(r, "ours")]
        side[name] = {"workdir": str(wd), "tau": tau, "gated_max_pushes": budget, "sweep": sweep, "episodes": eps}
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
