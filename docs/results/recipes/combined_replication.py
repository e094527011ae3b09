"""The pre-registered replication of the lever confirm_combined on validation scenes no lever used.

Usage (from the repository root, after ``python -m jpg.evaluate --workdir LEVER --sweep --scenes
1200 --against CONFIRM10K``, which runs ours of both workdirs on the validation block's first
1,200 scenes and caches the episodes):

    python docs/results/recipes/combined_replication.py LEVER CONFIRM10K [--json FILE]

It compares the lever's ours at tau 0.8 with the confirmation's ours at tau 0.7 (the taus each
run's sweep picked on the first 600 scenes, fixed before this ran), paired by scene, on
validation scenes 4,000,600-4,001,199 only, for training seeds 3 and 4 and over seeds and scenes
(``jpg.eval.stats.paired_tcr`` and ``paired_scenes``, as the CLI's comparison).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from jpg.eval.stats import paired_scenes, paired_tcr

SCENES = range(4_000_600, 4_001_200)
RUNS = ("ours", "ours-seed4")  # training seeds 3 and 4


def episodes(workdir: Path, run: str, tau: float) -> list[dict]:
    """The run's one-grasp episodes at ``tau`` (budget 5) on SCENES, in scene order, from one policy."""
    found: dict[int, dict] = {}
    for line in (workdir / "eval" / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r["method"] != run or f"{r['tau']:.4f}" != f"{tau:.4f}" or r["max_pushes"] != 5:
            continue
        if r.get("case") is not None or r.get("retry_actions") is not None or r["seed"] not in SCENES:
            continue
        found[r["seed"]] = r
    policies = {r["provenance"]["policy"] for r in found.values()}
    if len(found) != len(SCENES) or len(policies) != 1:
        sys.exit(f"{workdir}: {run} at tau {tau}: {len(found)} of {len(SCENES)} scenes, {len(policies)} policies")
    return [found[s] for s in SCENES]


def main(lever: Path, base: Path, out: Path | None) -> None:
    a = [episodes(lever, r, 0.8) for r in RUNS]
    b = [episodes(base, r, 0.7) for r in RUNS]
    report = {"scenes": [SCENES.start, SCENES.stop - 1], "per_seed": [], "lever_tau": 0.8, "base_tau": 0.7}
    for run, x, y in zip(RUNS, a, b):
        p = paired_tcr(x, y)
        tcr = (sum(e["grasp_success"] for e in x) / len(x), sum(e["grasp_success"] for e in y) / len(y))
        report["per_seed"].append({"run": run, "lever_tcr": tcr[0], "base_tcr": tcr[1], **p})
        print(
            f"{run}: TCR {tcr[0]:.1%} vs {tcr[1]:.1%}, {100 * p['diff']:+.1f} points "
            f"[{100 * p['ci'][0]:+.1f}, {100 * p['ci'][1]:+.1f}], McNemar p {p['mcnemar_p']:.3g}"
        )
    both = paired_scenes(a, b)
    report["both"] = both
    lo, hi = both["ci_scenes"]
    print(
        f"over seeds and scenes: {100 * both['diff']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}], "
        f"p_scenes {both['p_scenes']:.3g}"
    )
    if out is not None:
        out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 4 and args[2] == "--json":
        main(Path(args[0]), Path(args[1]), Path(args[3]))
    elif len(args) == 2:
        main(Path(args[0]), Path(args[1]), None)
    else:
        sys.exit(__doc__)
