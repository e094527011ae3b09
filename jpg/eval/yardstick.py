"""The report's yardstick sections: each gated method's tau by every rule, every method at
its own best point, the TCR gap at matched pushes, PSR by the P a push starts from, the
retry protocol's table and the per-case paired tests (results.json's ``tau_choices``,
``at_max_tcr``, ``frontier_gap``, ``psr_by_p``, ``retry`` and ``cases``), and the figure
of the matched-push gap. Only draws and writes what :func:`jpg.eval.protocol.evaluate`
computed."""

from __future__ import annotations

from pathlib import Path

from jpg import plots
from jpg.eval import methods as methods_lib
from jpg.eval.methods import REFERENCE


def in_table_order(names) -> list[str]:
    """``names`` in the registry's (Table I's) order: ours first, then the others as registered."""
    return [m for m in methods_lib.names() if m in names]


def _pct(v, digits: int = 1) -> str:
    return "n/a" if v is None else f"{100 * v:.{digits}f}%"


def _signed(v, ci) -> str:
    if v is None:
        return "n/a"
    lo, hi = ci if ci else (None, None)
    inner = "" if lo is None or hi is None else f" [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    return f"{100 * v:+.1f}{inner}"


def md_table(head: str, names: list[str], rows: dict[str, list[str]]) -> list[str]:
    """A markdown table: ``head`` over the row names, one column per name, ``rows`` their cells."""
    lines = [f"| {head} | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    return lines + [f"| {r} | " + " | ".join(cells) + " |" for r, cells in rows.items()]


def tau_choice_lines(results: dict) -> list[str]:
    choices = results.get("tau_choices") or {}
    if not choices:
        return []
    rules = list(next(iter(choices.values())))
    lines = [
        "The tau each rule picks from each gated method's own validation sweep (`max_tcr_1se_scenes` takes its "
        "standard error over the validation scenes, the same for every method; `max_tcr_1se` over the pooled "
        "episodes, narrower for a method with several training seeds):",
        "",
        "| method | " + " | ".join(rules) + " |",
        "|---" * (len(rules) + 1) + "|",
    ]
    for m in in_table_order(choices):
        lines.append(f"| {m} | " + " | ".join(f"{choices[m][r]:g}" for r in rules) + " |")
    return [*lines, ""]


def at_max_tcr_lines(results: dict) -> list[str]:
    at = results.get("at_max_tcr") or {}
    if not at:
        return []
    lines = [
        "Every gated method at its own max-TCR tau (each at its best point on its validation sweep), test scenes:",
        "",
        "| method | tau | TCR | APC | ours vs it [95%] | p_scenes |",
        "|---|---:|---:|---:|---|---:|",
    ]
    for m in in_table_order(at["methods"]):
        v, q = at["methods"][m], at.get("paired", {}).get(m)
        tail = f" {_signed(q['diff'], q.get('ci_scenes'))} | {q['p_scenes']:.3g} |" if q else " | |"
        lines.append(f"| {m} | {at['taus'][m]:g} | {_pct(v['tcr'])} | {v['apc']:.2f} |" + tail)
    return [*lines, ""]


def frontier_gap_lines(results: dict) -> list[str]:
    gaps = results.get("frontier_gap") or {}
    if not gaps:
        return []
    first = next(iter(gaps.values()))
    lines = [
        f"At matched effort (validation scenes): ours at its tau ({_pct(first['tcr'])} at APC {first['apc']:.2f}) "
        "against each gated method's frontier read off at ours' APC (linear between its swept taus; a two-level "
        "bootstrap over training seeds and scenes; `defined`: the share of draws where ours' APC lies within "
        "its range). Drawn as `figures/frontier_gap.png`.",
        "",
        "| method | its TCR at ours' APC | ours ahead by [95%] | defined |",
        "|---|---:|---|---:|",
    ]
    for m in in_table_order(gaps):
        g = gaps[m]
        lines.append(f"| {m} | {_pct(g['other_tcr'])} | {_signed(g['diff'], g['ci'])} | {g['defined']:.0%} |")
    return [*lines, ""]


def psr_lines(results: dict) -> list[str]:
    by = {m: v for m, v in (results.get("psr_by_p") or {}).items() if v["pushes"]}
    if not by:
        return []
    edges = [(b[0], b[1]) for b in next(iter(by.values()))["bins"]]
    lines = [
        "PSR as the paper defines it (the share of pushes after which P rose), by the P each push starts from "
        "(test scenes; pushes in brackets), and the share of the pushing episodes whose P reached their tau:",
        "",
        "| method | all | " + " | ".join(f"{lo:.1f}-{hi:.1f}" for lo, hi in edges) + " | reached tau |",
        "|---" * (len(edges) + 3) + "|",
    ]
    for m in in_table_order(by):
        v = by[m]
        cells = [f"{_pct(b[4], 0)} ({b[2]})" if b[2] else "" for b in v["bins"]]
        lines.append(f"| {m} | {_pct(v['psr'])} | " + " | ".join(cells) + f" | {_pct(v['reach_tau'])} |")
    return [*lines, ""]


def retry_lines(results: dict) -> list[str]:
    retry = results.get("retry") or {}
    if not retry:
        return []
    ms = retry["methods"]
    names = in_table_order(ms)
    lines = [
        f"The retry protocol (Xu et al. 2021, VFT): after a missed grasp the episode goes on until the target is "
        f"lifted or {retry['actions']} actions (pushes and grasps) are spent, each method at its own tau. "
        "Completion [95%], grasp success over every grasp, actions per completed task:",
        "",
        "| scenes | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]

    def cell(v):
        if not v["episodes"]:
            return ""
        lo, hi = v["completion_ci"]
        apc = "n/a" if v["actions_per_completion"] is None else f"{v['actions_per_completion']:.2f}"
        return f"{_pct(v['completion'], 0)} [{100 * lo:.0f}, {100 * hi:.0f}] / {_pct(v['grasp_success'], 0)} / {apc}"

    lines.append("| random (test) | " + " | ".join(cell(ms[m]) for m in names) + " |")
    for c, row in (retry.get("cases") or {}).items():
        lines.append(f"| {c} | " + " | ".join(cell(row[m]) for m in names) + " |")
    return [*lines, ""]


def case_paired_lines(results: dict) -> list[str]:
    cases = results.get("cases") or {}
    rows = {c: {m: v["paired"] for m, v in row.items() if "paired" in v} for c, row in cases.items()}
    if not any(rows.values()):
        return []
    names = in_table_order(next(r for r in rows.values() if r))
    cells = {
        c: [f"{_signed(row[m]['diff'], row[m]['ci_scenes'])}, {row[m]['p_scenes']:.2g}" for m in names]
        for c, row in rows.items()
    }
    return [
        "Ours against each method on every hand-built case, paired by variant (and over training seeds): the "
        "difference in TCR points [95%], p_scenes:",
        "",
        *md_table("case", names, cells),
        "",
    ]


def lines(results: dict) -> list[str]:
    """Every yardstick section of the report, in order."""
    return [
        *tau_choice_lines(results),
        *at_max_tcr_lines(results),
        *frontier_gap_lines(results),
        *psr_lines(results),
        *retry_lines(results),
        *case_paired_lines(results),
    ]


def plot_frontier_gap(results: dict, path: Path) -> None:
    """Every gated method's validation frontier (TCR against APC), ours' operating point,
    and each other's TCR read off at ours' APC: the matched-effort gap as a picture."""
    fr, gaps = results.get("frontier") or {}, results.get("frontier_gap") or {}
    if not gaps:
        return
    fig, ax = plots.subplots(figsize=(6.5, 4.5))
    first = next(iter(gaps.values()))
    ax.axvline(first["apc"], color="0.6", lw=1, ls="--")
    for m in in_table_order(fr):
        pts = sorted(fr[m], key=lambda q: q["apc"])
        (line,) = ax.plot([q["apc"] for q in pts], [q["tcr"] for q in pts], "o-", ms=4, label=m)
        if m in gaps and gaps[m]["other_tcr"] is not None:
            g = gaps[m]
            ax.plot(g["apc"], g["other_tcr"], "s", ms=7, mfc="none", mec=line.get_color())
            ax.annotate(f"{100 * g['diff']:+.1f}", (g["apc"], g["other_tcr"]), xytext=(6, -4), fontsize=8,
                        textcoords="offset points", color=line.get_color())  # fmt: skip
    ax.plot(first["apc"], first["tcr"], "*", ms=14, color="k", label=f"{REFERENCE} at its tau")
    ax.set_xlabel("average push count (APC)")
    ax.set_ylabel("task completion rate (TCR)")
    ax.set_title("Validation frontiers: ours' lead at its own APC (squares: the others read off there)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    plots.save(fig, path)
