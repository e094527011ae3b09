"""``python -m jpg.scenes``: what a scene config's random clutter is like, measured.

For ``--scenes`` seeds from ``--first-seed`` it resets the env, records where the
target and the blocks lie, then grasps the target at once (the ``direct`` baseline) and
prints the direct-grasp rate, split by the target's distance from the floor's centre,
with the clutter's statistics: blocks in the workspace, the blocks' mean distance from the
centre and mean height. This is how a change to the simulator is
checked for a shift in the scenes (run it before and after, same seeds), and where the
README's direct-grasp figures come from.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from jpg.eval.stats import wilson
from jpg.progress import bar as progress_bar
from jpg.sim.env import PushGraspEnv

DISTANCE_BINS_M = (0.0, 0.04, 0.08, 1.0)  # target distance from the floor's centre


def measure(scene: str | None, first_seed: int, scenes: int, progress: bool = True) -> dict:
    """Per-seed records and their summary (see the module docstring)."""
    env = PushGraspEnv(scene)
    records = []
    try:
        for seed in progress_bar(range(first_seed, first_seed + scenes), desc="scenes", progress=progress):
            _, info = env.reset(seed=seed)
            world = env.world
            poses = [world.pose(u)[0] for u in world.blocks]
            target = np.asarray(info["target_position"])
            _, _, _, _, ginfo = env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
            records.append(
                {
                    "seed": seed,
                    "target_distance_m": float(np.hypot(target[0], target[1])),
                    "in_workspace": int(sum(world.in_workspace(u) for u in world.blocks)),
                    "mean_block_height_m": float(np.mean([p[2] for p in poses])),
                    "mean_block_distance_m": float(np.mean([np.hypot(p[0], p[1]) for p in poses])),
                    "success": bool(ginfo["grasp_success"]),
                }
            )
    finally:
        env.close()
    return {"records": records, "summary": summarise(records)}


def summarise(records: list[dict]) -> dict:
    n = len(records)
    k = sum(r["success"] for r in records)
    out = {
        "scenes": n,
        "direct_successes": k,
        "direct_rate": k / n if n else float("nan"),
        "direct_rate_ci": wilson(k, n),
        "blocks_in_workspace": float(np.mean([r["in_workspace"] for r in records])),
        "mean_block_height_m": float(np.mean([r["mean_block_height_m"] for r in records])),
        "mean_block_distance_m": float(np.mean([r["mean_block_distance_m"] for r in records])),
        "by_distance": [],
    }
    for lo, hi in zip(DISTANCE_BINS_M, DISTANCE_BINS_M[1:]):
        part = [r for r in records if lo <= r["target_distance_m"] < hi]
        kk = sum(r["success"] for r in part)
        out["by_distance"].append(
            {"from_m": lo, "to_m": hi, "scenes": len(part), "rate": kk / len(part) if part else float("nan")}
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jpg.scenes", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default=None, help="scene TOML (default: envs/clutter11.toml)")
    parser.add_argument("--first-seed", type=int, default=5_000_000, help="first scene seed (default 5,000,000)")
    parser.add_argument("--scenes", type=int, default=300, help="how many seeds (default 300)")
    parser.add_argument("--json", metavar="FILE", help="also write the records and the summary as JSON")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error(f"--scenes must be at least 1, got {args.scenes}")
    res = measure(args.scene, args.first_seed, args.scenes, progress=not args.no_progress)
    s = res["summary"]
    lo, hi = s["direct_rate_ci"]
    print(
        f"direct grasp: {s['direct_successes']} of {s['scenes']} scenes ({100 * s['direct_rate']:.1f} %, "
        f"95 % interval {100 * lo:.1f}-{100 * hi:.1f}), seeds {args.first_seed}..{args.first_seed + args.scenes - 1}"
    )
    for b in s["by_distance"]:
        rate = "n/a" if b["scenes"] == 0 else f"{100 * b['rate']:.0f} %"
        print(f"  target {100 * b['from_m']:.0f}-{100 * b['to_m']:.0f} cm from the centre: {rate} of {b['scenes']}")
    print(
        f"clutter: {s['blocks_in_workspace']:.2f} blocks in the workspace; block centres "
        f"{100 * s['mean_block_distance_m']:.2f} cm from the floor's centre and "
        f"{100 * s['mean_block_height_m']:.2f} cm "
        "above the floor on average"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
