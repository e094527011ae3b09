"""Statistics of evaluation episodes: rates with Wilson intervals, bootstrap intervals,
the exact McNemar test, paired differences and means across training seeds, and the
intervals that include the scenes (:func:`paired_scenes`: a two-level bootstrap over
training seeds and scenes, a sign-flip test over scenes), PSR's interval over episodes and
the GSP's calibration at the moment of the grasp (:func:`at_grasp`)."""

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
    ci = bootstrap_mean(d, n_boot, seed)
    return {
        "diff": float(d.mean()) if len(d) else math.nan,
        "ci": ci,
        "ci_scenes": ci,  # one training seed: the bootstrap over scenes is the interval over scenes
        "p_scenes": sign_flip_p(d, seed=seed),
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
            "psr": psr_interval(episodes),  # resampling episodes: an episode's pushes are not independent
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


# ------------------------------------------------------------------ intervals that include the scenes
def _success(episodes: list[dict]) -> np.ndarray:
    return np.array([e["grasp_success"] for e in episodes], float)


def sign_flip_p(d, n_perm: int = 20_000, seed: int = 0) -> float:
    """Two-sided p-value of a mean per-scene difference ``d`` (n,) against 0: a sign-flip
    permutation test over scenes (each scene's difference keeps its size and takes a random
    sign), with the observed one counted among the permutations."""
    d = np.asarray(d, float)
    if len(d) == 0 or not np.any(d):
        return 1.0
    rng = np.random.default_rng(seed)
    observed = abs(d.mean())
    count = 0
    for start in range(0, n_perm, 2_000):  # in blocks: a (n_perm, n) array of signs can be large
        k = min(2_000, n_perm - start)
        signs = rng.integers(0, 2, (k, len(d))) * 2 - 1
        count += int(np.sum(np.abs((signs * d).mean(axis=1)) >= observed - 1e-12))
    return (count + 1) / (n_perm + 1)


def paired_scenes(ours: list[list[dict]], other: list[list[dict]], n_boot: int = 2000, seed: int = 0) -> dict:
    """Ours against another method over scenes and training seeds (``[seed][scene]`` episode
    lists; the same scenes in the same order for every seed and both methods): the mean
    difference in TCR, ``ci_scenes`` from a two-level bootstrap (training seeds, then scenes:
    both sources of variance) and ``p_scenes`` from a sign-flip test of the seed-averaged
    per-scene difference. With one training seed the bootstrap is over scenes alone."""
    for a, b in zip(ours, other, strict=True):
        if [e["seed"] for e in a] != [e["seed"] for e in b] or [e["seed"] for e in a] != [e["seed"] for e in ours[0]]:
            raise ValueError("paired statistics need the same scenes in the same order for both methods")
    d = np.stack([_success(a) - _success(b) for a, b in zip(ours, other)])  # (seeds, scenes)
    k, n = d.shape
    if n == 0:
        return {"diff": math.nan, "ci_scenes": (math.nan, math.nan), "p_scenes": 1.0, "n_scenes": 0, "n_seeds": k}
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, k, (n_boot, k)) if k > 1 else np.zeros((n_boot, 1), int)
    scenes = rng.integers(0, n, (n_boot, n))
    means = d[seeds[:, :, None], scenes[:, None, :]].mean(axis=(1, 2))  # (n_boot,): seeds, then scenes
    return {
        "diff": float(d.mean()),
        "ci_scenes": (float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))),
        "p_scenes": sign_flip_p(d.mean(axis=0), seed=seed),
        "n_scenes": n,
        "n_seeds": k,
    }


def seeds_scenes_ci(per_seed: list[list[dict]], n_boot: int = 2000, seed: int = 0) -> dict:
    """A trained method's Table I intervals over training seeds and scenes (``[seed][scene]``
    episode lists, the same scenes for every seed): a two-level percentile bootstrap (draw
    the seeds, then the scenes, each with replacement) of each figure as a ratio of sums over
    the drawn episodes (GSR: successes / grasps; TCR: successes / episodes; APC: pushes /
    episodes; PSR: rises / pushes), so the interval holds the scenes' variance as well as
    the seeds'. ``{"gsr", "tcr", "apc", "psr"}: (lo, hi)``."""
    k, n = len(per_seed), len(per_seed[0]) if per_seed else 0
    if k == 0 or n == 0 or any(len(eps) != n for eps in per_seed):
        raise ValueError(f"need every seed's episodes on the same scenes, got lengths {[len(e) for e in per_seed]}")

    def arr(f):
        return np.array([[f(e) for e in eps] for eps in per_seed], float)  # (seeds, scenes)

    parts = {
        "gsr": (arr(lambda e: e["grasp_success"]), arr(lambda e: e["grasped"])),
        "tcr": (arr(lambda e: e["grasp_success"]), np.ones((k, n))),
        "apc": (arr(lambda e: e["pushes"]), np.ones((k, n))),
        "psr": (arr(lambda e: sum(b > a for a, b in zip(e["p"][:-1], e["p"][1:]))), arr(lambda e: e["pushes"])),
    }
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, k, (n_boot, k))
    scenes = rng.integers(0, n, (n_boot, n))
    out = {}
    for name, (num, den) in parts.items():
        top = num[seeds[:, :, None], scenes[:, None, :]].sum(axis=(1, 2))
        bot = den[seeds[:, :, None], scenes[:, None, :]].sum(axis=(1, 2))
        ratio = np.where(bot > 0, top / np.maximum(bot, 1), np.nan)
        out[name] = (
            (float(np.nanquantile(ratio, 0.025)), float(np.nanquantile(ratio, 0.975)))
            if np.isfinite(ratio).any()
            else (math.nan, math.nan)
        )
    return out


def psr_interval(episodes: list[dict], n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
    """PSR's 95% interval resampling episodes (a push's success is not independent of the
    other pushes of its episode): the percentile bootstrap of sum(rises) / sum(pushes)."""
    rises = np.array([sum(b > a for a, b in zip(e["p"][:-1], e["p"][1:])) for e in episodes], float)
    pushes = np.array([e["pushes"] for e in episodes], float)
    if pushes.sum() == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(episodes), (n_boot, len(episodes)))
    tot = pushes[idx].sum(axis=1)
    ratio = np.where(tot > 0, rises[idx].sum(axis=1) / np.maximum(tot, 1), np.nan)
    return (float(np.nanquantile(ratio, 0.025)), float(np.nanquantile(ratio, 0.975)))


def at_grasp(episodes: list[dict], bins: int = 10) -> dict:
    """Is the gate fooled? The GSP's calibration at the moment of the grasp: P just before
    each grasp (the episode's last P) against whether it lifted the target. ``ece``, the
    mean P and the success rate, and the reliability ``bins`` (equal widths of P; each
    ``[low, high, n, mean P, success rate]``). A pusher that raises P without raising
    success shows here as a mean P above the success rate."""
    p = np.array([e["p"][-1] for e in episodes if e["grasped"]], float)
    y = np.array([e["grasp_success"] for e in episodes if e["grasped"]], float)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        m = which == b
        if m.any():
            ece += m.mean() * abs(p[m].mean() - y[m].mean())
            table.append([float(edges[b]), float(edges[b + 1]), int(m.sum()), float(p[m].mean()), float(y[m].mean())])
    return {
        "grasps": len(p),
        "mean_p": float(p.mean()) if len(p) else math.nan,
        "success_rate": float(y.mean()) if len(y) else math.nan,
        "ece": float(ece) if len(p) else math.nan,
        "bins": table,
    }


# ------------------------------------------------------------------ the yardstick: PSR by P, frontier, retries
P_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def psr_by_p(episodes: list[dict], edges=P_EDGES) -> dict:
    """PSR as the paper defines it, "the percentage of pushing actions that led to an
    increase in grasp success probability", per push and by the P the push starts from:
    ``bins`` ``[[low, high, pushes, rises, psr, mean dP]]`` (``psr`` and ``mean dP`` null
    where no push starts in the bin), ``psr`` over every push, and beside them
    ``reach_tau``: of the episodes that push at all, the share whose last P is at least
    their tau (the per-episode view: did the pushes get P where the gate lets the grasp
    go?)."""
    starts, gains = [], []
    for e in episodes:
        for a, b in zip(e["p"][:-1], e["p"][1:]):
            starts.append(a)
            gains.append(b - a)
    starts, gains = np.asarray(starts, float), np.asarray(gains, float)
    which = np.clip(np.digitize(starts, np.asarray(edges[1:-1])), 0, len(edges) - 2)
    bins = []
    for i in range(len(edges) - 1):
        m = which == i
        n = int(m.sum())
        rises = int(np.sum(gains[m] > 0))
        psr, dp = (rises / n, float(gains[m].mean())) if n else (None, None)
        bins.append([float(edges[i]), float(edges[i + 1]), n, rises, psr, dp])
    pushing = [e for e in episodes if e["pushes"] > 0]
    reached = sum(e["p"][-1] >= e["tau"] for e in pushing)
    return {
        "bins": bins,
        "pushes": int(len(gains)),
        "psr": float(np.mean(gains > 0)) if len(gains) else None,
        "reach_tau": reached / len(pushing) if pushing else None,
        "pushing_episodes": len(pushing),
    }


def _curve(success: np.ndarray, pushes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(apc, tcr)`` per tau from ``(taus, ..., scenes)`` arrays, sorted by APC."""
    axes = tuple(range(1, success.ndim))
    apc, tcr = pushes.mean(axis=axes), success.mean(axis=axes)
    order = np.argsort(apc, kind="stable")
    return apc[order], tcr[order]


def _gap_at(apc_ref: float, tcr_ref: float, apc: np.ndarray, tcr: np.ndarray) -> float:
    """The reference point's TCR minus the other curve's, read off at the reference's APC
    (linear between the other's sweep points); nan outside the other's range of APC."""
    if not apc[0] - 1e-9 <= apc_ref <= apc[-1] + 1e-9:
        return math.nan
    return float(tcr_ref - np.interp(apc_ref, apc, tcr))


def matched_apc_gap(
    ours: dict, other: dict, tau: float, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> dict:
    """The TCR gap at matched effort: ours at its operating point ``tau`` against the other
    method's validation frontier (TCR against APC over its swept taus, linear between
    them) read off at ours' APC. ``ours`` and ``other`` are ``{"taus": [...], "success":
    (taus, runs, scenes), "pushes": (taus, runs, scenes)}`` on the same scenes. The
    interval is a two-level bootstrap: each method's runs (training seeds) drawn with
    replacement, then the scenes, shared by both (the pairing); ours' tau stays fixed.
    ``defined`` is the share of draws where ours' APC lies within the other's range (the
    gap is not extrapolated). Returns ``{"diff", "ci", "apc", "tcr", "other_tcr",
    "defined"}`` (``diff`` null when ours' APC is outside the other's range)."""
    s_o, p_o = np.asarray(ours["success"], float), np.asarray(ours["pushes"], float)
    s_x, p_x = np.asarray(other["success"], float), np.asarray(other["pushes"], float)
    if s_o.shape[-1] != s_x.shape[-1]:
        raise ValueError(f"the two methods must share their scenes: {s_o.shape[-1]} and {s_x.shape[-1]}")
    i = list(ours["taus"]).index(tau)
    apc_o, tcr_o = float(p_o[i].mean()), float(s_o[i].mean())
    apc_x, tcr_x = _curve(s_x, p_x)
    diff = _gap_at(apc_o, tcr_o, apc_x, tcr_x)
    rng = np.random.default_rng(seed)
    n = s_o.shape[-1]
    draws = []
    for _ in range(n_boot):
        scenes = rng.integers(0, n, n)
        ro = rng.integers(0, s_o.shape[1], s_o.shape[1])
        rx = rng.integers(0, s_x.shape[1], s_x.shape[1])
        so, po = s_o[i][np.ix_(ro, scenes)], p_o[i][np.ix_(ro, scenes)]
        a, t = _curve(s_x[:, rx][:, :, scenes], p_x[:, rx][:, :, scenes])
        draws.append(_gap_at(float(po.mean()), float(so.mean()), a, t))
    draws = np.asarray(draws)
    ok = np.isfinite(draws)
    lo = (1 - level) / 2
    ci = (float(np.quantile(draws[ok], lo)), float(np.quantile(draws[ok], 1 - lo))) if ok.any() else (None, None)
    return {
        "diff": None if math.isnan(diff) else diff,
        "ci": ci,
        "apc": apc_o,
        "tcr": tcr_o,
        "other_tcr": None if math.isnan(diff) else tcr_o - diff,
        "defined": float(ok.mean()),
    }


def retry_metrics(episodes: list[dict]) -> dict:
    """The retry protocol's figures (records of :meth:`jpg.eval.episodes.Worker.episode`
    with ``actions``): ``completion`` (the target lifted within the budget) with its Wilson
    interval, ``grasp_success`` over every grasp attempted, ``actions_per_completion`` (the
    mean actions, pushes and grasps, of the completed tasks: Xu's "motions", VFT's
    "actions"), ``grasps_per_episode`` and how many were lost out of the workspace."""
    n = len(episodes)
    done = [e for e in episodes if e["grasp_success"]]
    grasps = [g for e in episodes for g in e["grasps"]]
    return {
        "episodes": n,
        "completion": len(done) / n if n else None,
        "completion_ci": wilson(len(done), n),
        "grasps": len(grasps),
        "grasp_success": float(np.mean(grasps)) if grasps else None,
        "actions_per_completion": float(np.mean([e["actions"] for e in done])) if done else None,
        "pushes_per_episode": float(np.mean([e["pushes"] for e in episodes])) if n else None,
        "out_of_workspace": sum(bool(e["out_of_workspace"]) for e in episodes),
    }
