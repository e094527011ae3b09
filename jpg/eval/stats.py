"""Statistics of evaluation episodes: rates with Wilson intervals, bootstrap intervals,
the exact McNemar test, paired differences and means across training seeds."""

from __future__ import annotations

import math

import numpy as np

OUTCOMES = ("stopped", "stopped_success", "pushes_used_up", "pushes_used_up_success", "out_of_workspace")
# Student's t quantile 0.975 for 1..10 degrees of freedom (then about 2.2)
T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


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
    """Percentile bootstrap interval of the mean of ``x`` (fixed seed: the same interval
    for the same data)."""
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
    """One method against another on the same scenes: the paired difference in task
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


def outcomes(episodes: list[dict], gated: bool) -> dict:
    """How the episodes ended: ``stopped`` (P reached the episode's tau, so the grasp came
    early; ``gated`` methods only), ``pushes_used_up`` (the grasp came after every push, or
    at once for a method that does not push), ``out_of_workspace`` (no grasp);
    ``*_success``: of those, the grasps that lifted the target. Tells a failed gate (a
    confident grasp that missed) from a pusher that never got P up."""
    out = dict.fromkeys(OUTCOMES, 0)
    for e in episodes:
        if e["out_of_workspace"]:
            out["out_of_workspace"] += 1
            continue
        kind = "stopped" if gated and e["p"][-1] >= e["tau"] else "pushes_used_up"
        out[kind] += 1
        out[kind + "_success"] += bool(e["grasp_success"])
    return out


def metrics(episodes: list[dict], gated: bool = False) -> dict:
    """GSR, TCR, APC, PSR and their 95% intervals from episode records, and how the
    episodes ended (:func:`outcomes`; ``gated``: the method stops once P >= tau)."""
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
        **outcomes(episodes, gated),
        "ci": {
            "gsr": wilson(succ, grasps),
            "tcr": wilson(succ, n),
            "apc": bootstrap_mean(pushes),
            "psr": wilson(rises, total_pushes),
        },
    }


def across_seeds(values: list[float]) -> dict:
    """Mean and 95% t-interval of one figure over training seeds (the interval is nan for one)."""
    x = np.asarray(values, float)
    if len(x) < 2:
        return {"mean": float(x.mean()) if len(x) else math.nan, "ci": (math.nan, math.nan), "n": len(x)}
    half = T_975[min(len(x) - 1, len(T_975)) - 1] * x.std(ddof=1) / math.sqrt(len(x))
    return {"mean": float(x.mean()), "ci": (float(x.mean() - half), float(x.mean() + half)), "n": len(x)}


def mean_table(tables: list[dict]) -> dict:
    """One method's figures averaged over training seeds, each with its interval across them."""
    out = {k: float(np.mean([t[k] for t in tables])) for k in ("gsr", "tcr", "apc", "psr")}
    out["across"] = {k: across_seeds([t[k] for t in tables]) for k in ("gsr", "tcr", "apc", "psr")}
    out["ci"] = {k: out["across"][k]["ci"] for k in ("gsr", "tcr", "apc", "psr")}
    for k in ("episodes", "grasps", "successes", "pushes", *OUTCOMES):
        out[k] = sum(t[k] for t in tables)
    return out
