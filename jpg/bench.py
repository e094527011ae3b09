"""Benchmarks: ``python -m jpg.bench [env|all] [--json FILE]``.

Each benchmark prints a table of medians over repeats (these machines are shared and
noisy: trust medians and ratios measured in one run, not single timings) and returns
``{figure: value}`` with the unit in the figure's name. ``--json`` writes
``{bench: {figure: value}}``.

Benchmarks of later stages (collect, ae, gsp, sac) join here as they are built.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
from collections.abc import Callable

import numpy as np

TARGETS = {
    "env": {"reset_ms": 100.0, "push_ms": 100.0, "grasp_ms": 300.0, "memory_growth_mb_500_resets": 20.0},
}


def _rss_mb() -> float:
    """Resident memory of this process in MB (Linux /proc; falls back to the peak)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):  # pragma: no cover - non-Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _median_ms(samples: list[float]) -> float:
    return float(np.median(samples) * 1000)


def bench_env(repeats: int = 30, memory_resets: int = 500, progress: bool = True) -> dict[str, float]:
    """Reset (drop + settle), push, grasp, observation capture and render times; memory
    growth of one env over ``memory_resets`` resets."""
    import gymnasium as gym
    from tqdm import tqdm

    import jpg  # noqa: F401  (registers the env)

    env = gym.make(jpg.ENV_ID, render_mode="rgb_array").unwrapped
    rng = np.random.default_rng(0)
    resets, pushes, grasps, captures, renders = [], [], [], [], []
    for i in tqdm(range(repeats), desc="env: reset/push/grasp", disable=not progress):
        t0 = time.perf_counter()
        env.reset(seed=10_000 + i)
        resets.append(time.perf_counter() - t0)
        point = rng.uniform(-1, 1, size=3).astype(np.float32)
        t0 = time.perf_counter()
        _, _, terminated, _, _ = env.step({"primitive": 0, "point": point})
        pushes.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.world.capture()
        captures.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.render()
        renders.append(time.perf_counter() - t0)
        if not terminated:
            t0 = time.perf_counter()
            env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
            grasps.append(time.perf_counter() - t0)
    # Memory: warm up, then count growth over many resets of the same env.
    for i in range(20):
        env.reset(seed=i)
    gc.collect()
    before = _rss_mb()
    for i in tqdm(range(memory_resets), desc="env: memory over resets", disable=not progress):
        env.reset(seed=20_000 + i)
    gc.collect()
    growth = _rss_mb() - before
    env.close()
    return {
        "reset_ms": _median_ms(resets),
        "push_ms": _median_ms(pushes),
        "grasp_ms": _median_ms(grasps),
        "capture_ms": _median_ms(captures),
        "render_ms": _median_ms(renders),
        # scaled to 500 resets when fewer were measured (the target is per 500)
        "memory_growth_mb_500_resets": float(growth) * 500 / memory_resets,
        "repeats": float(repeats),
    }


BENCHES: dict[str, Callable[..., dict[str, float]]] = {"env": bench_env}


def _table(results: dict[str, dict[str, float]]) -> str:
    lines = [f"{'bench':<8} {'figure':<30} {'value':>12} {'target':>10}  ok", "-" * 68]
    for bench, figures in results.items():
        for name, value in figures.items():
            target = TARGETS.get(bench, {}).get(name)
            if target is None:
                t, ok = "", ""
            else:
                t = f"{'<=' if not name.endswith('_per_s') else '>='}{target:g}"
                ok = "yes" if (value <= target if not name.endswith("_per_s") else value >= target) else "NO"
            lines.append(f"{bench:<8} {name:<30} {value:>12.2f} {t:>10}  {ok}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m jpg.bench",
        description="Time the project's hot paths and print medians (with targets) as a table.",
    )
    parser.add_argument("which", nargs="?", default="all", choices=[*BENCHES, "all"], help="benchmark to run")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON {bench: {figure: value}}")
    parser.add_argument("--repeats", type=int, default=30, help="timed repeats per figure (default 30)")
    parser.add_argument(
        "--memory-resets", type=int, default=500, help="env: resets over which memory growth is measured (default 500)"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    names = list(BENCHES) if args.which == "all" else [args.which]
    results = {}
    for name in names:
        kwargs = {"memory_resets": args.memory_resets} if name == "env" else {}
        results[name] = BENCHES[name](repeats=args.repeats, progress=not args.no_progress, **kwargs)
    print(f"# jpg.bench on {platform.node()} ({os.cpu_count()} CPUs, Python {platform.python_version()})")
    print(_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
