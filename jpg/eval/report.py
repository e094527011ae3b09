"""Table I as text: the markdown tables, the run's ``report.md``, the figures (the
threshold sweep, the TCR-against-APC frontier, the paper's Fig. 5 filmstrip) and the
text of the comparisons on validation scenes."""

from __future__ import annotations

import json
import math
from pathlib import Path

from jpg import files as files_lib
from jpg import plots
from jpg.eval import methods as methods_lib
from jpg.eval import yardstick
from jpg.eval.methods import REFERENCE
from jpg.eval.protocol import PAPER, choose_tau
from jpg.recipe import TAU_RULES, Recipe
from jpg.workdir import Workdir


def sweep_text(sweep: list[dict], rule: str, fixed: float, method: str = REFERENCE) -> str:
    """The validation sweep as lines (TCR per tau, per training seed) and the tau ``rule`` picks."""
    lines = [f"validation sweep of {method} (TCR averaged over the training seeds; per seed in brackets)"]
    for q in sweep:
        seeds = ", ".join(f"{t:.0%}" for t in q["per_seed_tcr"])
        lines.append(f"  tau {q['tau']:.2f}: TCR {q['tcr']:.1%} [{seeds}]  GSR {q['gsr']:.1%}  APC {q['apc']:.2f}")
    lines.append(f"tau_rule {rule} picks tau = {choose_tau(sweep, rule, fixed):g}")
    needs = {"max_tcr_1se": "episodes", "max_tcr_1se_scenes": "scenes"}  # a sweep of older code lacks them
    others = [r for r in TAU_RULES if r not in (rule, "fixed") and all(needs.get(r, "tau") in q for q in sweep)]
    if others:
        lines.append("  (" + "; ".join(f"{r} would pick {choose_tau(sweep, r, fixed):g}" for r in others) + ")")
    return "\n".join(lines)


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
    if "ci_scenes" in res:
        lo, hi = res["ci_scenes"]
        lines.append(
            f"  over seeds and scenes: [{100 * lo:+.1f}, {100 * hi:+.1f}], p_scenes = {res['p_scenes']:.2g} "
            "(two-level bootstrap; sign-flip test over scenes)"
        )
    return "\n".join(lines)


def plot_filmstrip(rec: dict, path: Path) -> None:
    """The paper's Fig. 5 from ours' episode with its frames (``Results.filmstrip``)."""
    shots = rec["frames"]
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


def render(workdir: Path, recipe, results: dict) -> Path:
    """The eval stage's figures and report.md from ``results`` (``Results.to_json()``, with
    the filmstrip's frames where there are any), beside the run's SAC and GSP summaries."""
    wd = Workdir(workdir)
    plot_sweep(results, wd.figure("threshold_sweep"))
    plot_results_frontier(results, wd.figure("frontier"))
    plot_at_grasp(results, wd.figure("at_grasp"))
    yardstick.plot_frontier_gap(results, wd.figure("frontier_gap"))
    film = results.get("filmstrip")
    if film and film.get("frames"):
        plot_filmstrip(film, wd.figure("filmstrip"))
    extra = {}
    for name in (r.name for r in recipe.sac_runs()):
        if wd.sac(name).summary.exists():
            s = json.loads(wd.sac(name).summary.read_text())
            extra[f"SAC training ({name})"] = (
                f"{s['env_steps']} pushes over {s['episodes']} episodes ({s['skipped_scenes']} scenes skipped with "
                f"P >= tau at the start), {s['seconds'] / 60:.1f} min; last fifth: return "
                f"{fig_text(s['mean_return_last_fifth'], '.2f')}, "
                f"grasp success {fig_text(s['grasp_success_last_fifth'], '.2f')}"
            )
    if film:
        extra["Filmstrip"] = (
            f"evaluation scene {film['seed']}, {film['pushes']} push(es), P {[round(p, 2) for p in film['p']]}"
        )
    t = json.loads(wd.gsp_metrics.read_text()).get("test") if wd.gsp_metrics.exists() else None
    if t:
        extra["GSP on the test split"] = ", ".join(
            f"{k} {fig_text(t[key], '.3f')}"
            for k, key in (("accuracy", "accuracy"), ("F1", "f1"), ("AUC", "auc"), ("ECE", "ece"))
        )
    return write_report(workdir, results, recipe, extra)


def fig_text(v, spec: str) -> str:
    """A figure as text: undefined (null in a file, NaN in memory; :func:`_num`) is n/a."""
    return "n/a" if math.isnan(_num(v)) else format(v, spec)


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


def plot_frontier(curves: list[tuple[str, list[dict], float]], path: Path, scenes: int, what: str = REFERENCE) -> None:
    """Validation sweeps as task completion against pushes per episode, one curve per
    ``(label, sweep, chosen tau)``, each point named by its tau and the chosen one ringed:
    where two runs, or two budgets, trade pushes for completed tasks."""
    fig, ax = plots.subplots(figsize=(6, 4.5))
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray")
    for (label, sweep, chosen), color in zip(curves, colors):
        apc, tcr = [q["apc"] for q in sweep], [q["tcr"] for q in sweep]
        ax.plot(apc, tcr, "o-", color=color, label=label)
        for q in sweep:
            ax.annotate(f"{q['tau']:g}", (q["apc"], q["tcr"]), textcoords="offset points", xytext=(4, -10), fontsize=7)
            if q["tau"] == chosen:
                ax.plot(q["apc"], q["tcr"], "o", ms=13, mfc="none", mec=color)
    ax.set_xlabel("average push count (APC)")
    ax.set_ylabel("task completion rate (TCR)")
    ax.set_title(f"Validation sweeps of {what} on {scenes} scenes\n(tau at each point; ringed: chosen)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    plots.save(fig, path)


def plot_results_frontier(results: dict, path: Path) -> None:
    """Every gated method's validation sweep as TCR against APC (``frontier``), each one's
    own tau ringed."""
    fr = results.get("frontier") or {}
    if not any(fr.values()):
        return
    own = results.get("tau_per_method", {})
    curves = [(m, fr[m], own.get(m, {}).get("value")) for m in yardstick.in_table_order(fr) if fr[m]]
    plot_frontier(curves, path, results["tau"]["validation_scenes"], "every gated method")


def plot_at_grasp(results: dict, path: Path) -> None:
    """Reliability at the grasp: for each method, the success rate of its grasps against the
    mean P just before them, per bin of P (``at_grasp``); the diagonal is a calibrated GSP."""
    ag = {m: a for m, a in (results.get("at_grasp") or {}).items() if a and a.get("grasps")}
    if not ag:
        return
    fig, ax = plots.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
    for m in yardstick.in_table_order(ag):
        bins = ag[m]["bins"]  # the non-empty ones: [low, high, grasps, mean P, success rate]
        ax.plot([b[3] for b in bins], [b[4] for b in bins], "o-", ms=4, label=f"{m} (ECE {ag[m]['ece']:.2f})")
    ax.set_xlabel("P just before the grasp (bin mean)")
    ax.set_ylabel("grasp success rate")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title("Is the gate fooled? The GSP at the grasp, test scenes", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    plots.save(fig, path)


def _num(v: float | None) -> float:
    """A figure as a float: ``None`` is how a strict results.json holds an undefined one
    (:func:`jpg.files.finite`), NaN how it is in memory; both are NaN here."""
    return math.nan if v is None else v


def _fmt_rate(m: dict, k: str) -> str:
    v, (lo, hi) = _num(m[k]), m["ci"][k]
    if math.isnan(v):
        return "n/a"
    return f"{100 * v:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _fmt_apc(m: dict) -> str:
    lo, hi = m["ci"]["apc"]
    return f"{m['apc']:.2f} [{lo:.2f}, {hi:.2f}]"


def table(results: dict) -> str:
    """Markdown: our Table I (with 95% intervals) beside the paper's reported figures."""
    ms = results["methods"]
    names = yardstick.in_table_order(ms)
    privileged = [m for m in names if m in results.get("privileged", ())]
    head = "| Metric | " + " | ".join(f"{m} (privileged)" if m in privileged else m for m in names)
    head += " | paper: ours | paper: baseline |"
    sep = "|---" * (len(names) + 3) + "|"
    rows = []
    for k, label in (("gsr", "GSR"), ("tcr", "TCR"), ("apc", "APC"), ("psr", "PSR")):
        cells = [(_fmt_apc(ms[m]) if k == "apc" else _fmt_rate(ms[m], k)) for m in names]
        paper = [f"{PAPER[w][k]:.1f}" if k == "apc" else f"{100 * PAPER[w][k]:.0f}%" for w in ("ours", "baseline")]
        rows.append(f"| {label} | " + " | ".join(cells + paper) + " |")
    n = len(results.get("seeds", [])) or (ms[names[0]]["episodes"] if names else 0)
    k = len(results.get("training_seeds", [0]))
    spread = (
        f"; a trained policy's figures are the means over {k} training seeds, with 95% intervals from a "
        "two-level bootstrap (training seeds, then scenes), the other methods' Wilson (bootstrap for APC and "
        "PSR) intervals over the scenes: every interval holds the scenes' variance"
        if k > 1
        else " (brackets: 95% intervals)"
    )
    marked = (
        f" Privileged: {', '.join(privileged)} read simulator state beyond the observation (Method.privileged)."
        if privileged
        else ""
    )
    return "\n".join([head, sep, *rows]) + (
        f"\n\nMeasured in this run on {n} test scenes{spread}; the 'paper:' columns are the paper's reported figures."
        + marked
    )


def paired_table(results: dict) -> str:
    """Markdown: ours against every other method on the same test scenes. The interval and
    p-value include the scenes (over training seeds too, with several: a two-level bootstrap
    and a sign-flip test of the seed-averaged per-scene difference); a per-seed statistic
    (the exact McNemar test) is given only in the per-seed lines. Results written before
    these statistics existed keep their own columns, named as what they are."""
    paired = results.get("paired", {})
    if paired and all("p_scenes" in q for q in paired.values()):
        several = any("max_seed_mcnemar_p" in q for q in paired.values())
        counts = "ours only / other only" + (" (summed over seeds)" if several else "")
        exact = "" if several else " McNemar p (exact) |"  # one seed: its own exact test beside it
        over = "scenes and seeds" if several else "scenes"
        rows = [
            f"| ours vs | TCR difference [95%, {over}] | p (scenes) | {counts} |{exact}",
            "|---|---|---|---|" + ("" if several else "---|"),
        ]
        for m in yardstick.in_table_order(paired):
            q = paired[m]
            lo, hi = q["ci_scenes"]
            only = (q["ours_only_summed"], q["other_only_summed"]) if several else (q["ours_only"], q["other_only"])
            rows.append(
                f"| {m} | {100 * q['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] points | {q['p_scenes']:.3g} | "
                f"{only[0]} / {only[1]} |" + ("" if several else f" {q['mcnemar_p']:.3g} |")
            )
        return "\n".join(rows)
    # older results: with several training seeds, their 'mcnemar_p' was the largest of the seeds' and the
    # interval a t-interval across the seeds' differences on the same scenes
    several = len(results.get("training_seeds", [0])) > 1 or any("max_seed_mcnemar_p" in q for q in paired.values())
    if several:
        rows = [
            "| ours vs | TCR difference [95%, t across seeds, scenes fixed] | ours only / other only (summed over "
            "seeds) | largest per-seed McNemar p (exact) |",
            "|---|---|---|---|",
        ]
    else:
        rows = ["| ours vs | TCR difference [95%] | ours only / other only | McNemar p (exact) |", "|---|---|---|---|"]
    for m in yardstick.in_table_order(paired):
        q = paired[m]
        lo, hi = (_num(x) for x in q.get("ci", q.get("ci_across_seeds", (math.nan, math.nan))))
        rows.append(
            f"| {m} | {100 * _num(q['diff']):+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] points | "
            f"{q.get('ours_only', q.get('ours_only_summed'))} / {q.get('other_only', q.get('other_only_summed'))} | "
            f"{_num(q.get('mcnemar_p', q.get('max_seed_mcnemar_p'))):.3g} |"
        )
    return "\n".join(rows)


def _per_seed_lines(results: dict) -> list[str]:
    """With several training seeds: each seed's TCR per method, and what the table's means are."""
    per = results.get("per_seed", [])
    if len(per) < 2:
        return []
    names = yardstick.in_table_order(results["methods"])
    lines = [
        f"Trained with {len(per)} seeds {results['training_seeds']}: the table gives the means over seeds with "
        "95% intervals over seeds and scenes (a trained method) or over the scenes (the others). Per "
        "seed, each method's TCR, and ours against each other method with its exact McNemar p (that seed's "
        "scene pairs):",
        "",
        "| training seed | " + " | ".join(f"TCR {m}" for m in names) + " | ours vs (McNemar p, per seed) |",
        "|---" * (len(names) + 2) + "|",
    ]
    for t in per:
        cells = [f"{100 * t['methods'][m]['tcr']:.0f}%" for m in names]
        vs = "; ".join(f"{m} {100 * q['diff']:+.1f} (p {q['mcnemar_p']:.2g})" for m, q in t.get("paired", {}).items())
        lines.append(f"| {t['training_seed']} | " + " | ".join(cells) + f" | {vs} |")
    return [*lines, ""]


def _diagnostics(results: dict) -> list[str]:
    """How the episodes ended, the GSP at the grasp (``at_grasp``) and the scenes where the
    methods can differ (``strata``), for the methods of the table; none for older results."""
    names = yardstick.in_table_order(results["methods"])
    lines = [
        "How the test episodes ended (P >= tau: the gated methods' stop; the counts add up over training seeds):",
        "",
        "| method | stopped (lifted / all) | pushes used up (lifted / all) | target out |",
        "|---|---|---|---|",
    ]
    for m in names:
        v = results["methods"][m]
        if "stopped" in v:
            lines.append(
                f"| {m} | {v['stopped_success']} / {v['stopped']} | {v['pushes_used_up_success']} / "
                f"{v['pushes_used_up']} | {v['out_of_workspace']} |"
            )
    if "at_grasp" in results:
        lines += [
            "",
            "Is the gate fooled? P just before the grasp against what the grasp did (a pusher that raises P without "
            "raising success shows as a mean P above the success rate):",
            "",
            "| method | grasps | mean P | success rate | ECE |",
            "|---|---:|---:|---:|---:|",
        ]
        for m in names:
            a = results["at_grasp"].get(m)
            if a:
                lines.append(f"| {m} | {a['grasps']} | {a['mean_p']:.3f} | {a['success_rate']:.3f} | {a['ece']:.3f} |")
    if "strata" in results:
        st = results["strata"]
        lines += [
            "",
            f"TCR where the methods can differ: the {st['below_tau']['scenes']} test scenes whose first P is below "
            f"tau (a gated method pushes there), and the {st['at_or_above_tau']['scenes']} others:",
            "",
            "| scenes | " + " | ".join(names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for key, label in (("below_tau", "first P < tau"), ("at_or_above_tau", "first P >= tau")):
            cells = [f"{100 * st[key][m]:.1f}%" if st[key]["scenes"] else "-" for m in names]
            lines.append(f"| {label} ({st[key]['scenes']}) | " + " | ".join(cells) + " |")
        vt = st.get("visible_terciles")
        if vt:
            lo, hi = (fig_text(v, ".2f") for v in vt["edges"])  # null: no target was partly hidden
            for key, label in (
                ("low", f"partly hidden, visible <= {lo}"),
                ("mid", f"partly hidden, {lo} < visible <= {hi}"),
                ("high", f"partly hidden, visible > {hi}"),
                ("whole", "seen whole (visible = 1)"),
            ):
                if key not in vt:  # results of older code
                    continue
                cells = [f"{100 * vt[key][m]:.1f}%" if vt[key]["scenes"] else "-" for m in names]
                lines.append(f"| {label} ({vt[key]['scenes']}) | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _operating_points(results: dict) -> list[str]:
    """Each gated method's own tau (``tau_per_method``), the others at ours' tau
    (``at_ours_tau``), and the gated methods at other budgets (``budgets``)."""
    own = results.get("tau_per_method") or {}
    if not own:
        return []
    lines = [
        "Each gated method at its own tau, chosen by the same rule on its own validation sweep (the table above), "
        "and at ours' tau (where ours' sweep alone would have put it):",
        "",
        "| method | own tau | TCR at own tau | APC | TCR at ours' tau | APC | ours vs it at ours' tau [95%] | p |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    at = results.get("at_ours_tau") or {}
    for m in yardstick.in_table_order(own):
        v = results["methods"][m]
        row = f"| {m} | {own[m]['value']:g} | {100 * v['tcr']:.1f}% | {v['apc']:.2f} |"
        if m in at.get("methods", {}):
            w, q = at["methods"][m], at["paired"][m]
            lo, hi = q["ci_scenes"]
            row += (
                f" {100 * w['tcr']:.1f}% | {w['apc']:.2f} | {100 * q['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
                f" | {q['p_scenes']:.3g} |"
            )
        else:
            row += " | | | |"
        lines.append(row)
    budgets = results.get("budgets") or {}
    if budgets:
        first = next(iter(budgets.values()))
        names = yardstick.in_table_order(first)
        lines += [
            "",
            "The gated methods at other push budgets, each at its own tau, on the validation scenes (a column's "
            "episodes in brackets: scenes, times training seeds for a trained method): TCR / APC",
            "",
            "| budget | " + " | ".join(f"{m} ({first[m]['n']})" for m in names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for b, row in budgets.items():
            lines.append(
                f"| {b} | " + " | ".join(f"{100 * row[m]['tcr']:.1f}% / {row[m]['apc']:.2f}" for m in names) + " |"
            )
    return [*lines, ""]


def _cases(results: dict) -> list[str]:
    """TCR of every method on the hand-built cases (``cases``)."""
    cases = results.get("cases") or {}
    if not cases:
        return []
    names = yardstick.in_table_order(next(iter(cases.values())))
    cells = {c: [f"{100 * row[m]['tcr']:.0f}% ({row[m]['n']})" for m in names] for c, row in cases.items()}
    return [
        "Hand-built cases (jpg/eval/cases.py; TCR over the variants, and over training seeds for a trained method; "
        "'lone' is the control, where a direct grasp should succeed):",
        "",
        *yardstick.md_table("case", names, cells),
        "",
    ]


def _own_taus(results: dict) -> str:
    own = {m: v["value"] for m, v in (results.get("tau_per_method") or {}).items() if m != REFERENCE}
    if not own:
        return ""
    return (
        "each other gated method at its own, by the same rule on its own sweep ("
        + ", ".join(f"{m} {t:g}" for m, t in own.items())
        + "). "
    )


def _budget_sentence(results: dict) -> str:
    """How many pushes each kind of method had, naming only the methods of the table."""
    ms = results["methods"]
    gated = [m for m in yardstick.in_table_order(ms) if methods_lib.get(m).gated]
    others = [m for m in yardstick.in_table_order(ms) if not methods_lib.get(m).gated and methods_lib.get(m).pushes]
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
        f"method). tau = {results['tau']['value']:g} for ours, chosen by the rule '{results['tau']['rule']}' on "
        f"{results['tau']['validation_scenes']} validation scenes; {_own_taus(results)}"
        f"{_budget_sentence(results)}The",
        "paper's columns are its reported figures (its baseline is a height heuristic with a SAC trained without",
        "the GSP), not ours. heuristic_gsp and random_gsp push at the heuristic's or random points but stop like",
        "ours (P >= tau), so ours against them isolates the learnt push point from the gate.",
        "",
        "Paired on the same test scenes (the interval and p-value resample the scenes, and the training seeds "
        "where there are several):",
        "",
        paired_table(results),
        "",
        *_per_seed_lines(results),
        *_operating_points(results),
        *_diagnostics(results),
        *_cases(results),
        *yardstick.lines(results),
        f"Test scenes: seeds {results['seeds'][0]} .. {results['seeds'][-1]} ({len(results['seeds'])}); seed "
        f"blocks {results['seed_blocks']} (training, validation and test disjoint, checked). "
        + (
            f"The test ledger recorded this look: {results['ledger']}."
            if results.get("ledger")
            else "No test ledger line was recorded for this table (results of code older than the ledger's gate)."
        ),
        "",
    ]
    for k, v in extra.items():
        lines.append(f"- {k}: {v}")
    lines += [
        "",
        "Figures: `figures/gsp_accuracy.png` (Fig. 3), `figures/sac_reward.png` (Fig. 4),",
        "`figures/filmstrip.png` (Fig. 5), `figures/grasp_success_training.png` (Fig. 6),",
        "`figures/threshold_sweep.png` (TCR and APC against tau, validation scenes), `figures/frontier.png`",
        "(every gated method's TCR against APC on the validation scenes), `figures/at_grasp.png` (the GSP's",
        "reliability at the grasp, test scenes), `figures/frontier_gap.png` (ours' lead at its own APC over",
        "every gated method's validation frontier).",
        "",
    ]
    path = Workdir(workdir).report
    files_lib.write_bytes(path, "\n".join(lines).encode())
    return path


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
            )
        for m, d in t["paired"].items():
            lines.append(
                f"  {result['reference']} - {m}: {100 * d['diff']:+.1f} points "
                f"[{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}], {d['ours_only']} / {d['other_only']}, "
                f"McNemar p = {d['mcnemar_p']:.3g}"
            )
    if len(result["per_seed"]) > 1:
        lines.append("\nover the training seeds and the scenes (two-level bootstrap, sign-flip test):")
        for m, d in result.get("paired", {}).items():
            lo, hi = d["ci_scenes"]
            lines.append(
                f"  {result['reference']} - {m}: {100 * d['diff']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}], "
                f"p_scenes {d['p_scenes']:.3g}"
            )
    return "\n".join(lines)


def curve_label(root: Path, recipe: Recipe) -> str:
    return f"{Path(root).name}, at most {recipe.eval.pushes(REFERENCE)} pushes"
