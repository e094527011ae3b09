"""``python -m jpg.bench``: the command line, and the registry of benchmarks it runs."""

from __future__ import annotations

import argparse
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path

from jpg.bench.ae import bench_ae, profile_ae
from jpg.bench.collect import bench_collect
from jpg.bench.common import _table
from jpg.bench.env import bench_env, profile_env
from jpg.bench.gsp import bench_gsp, profile_gsp, thread_use_gsp
from jpg.bench.process import one_core, sync_dispatch
from jpg.bench.reference import (
    SBX_SCRIPT,
    TORCH_SCRIPT,
    run_sbx_reference,
    run_torch_reference,
    sbx_ratios,
    torch_ratios,
)
from jpg.bench.sac import bench_sac

BENCHES: dict[str, Callable[..., dict[str, float]]] = {
    "env": bench_env,
    "collect": bench_collect,
    "ae": bench_ae,
    "gsp": bench_gsp,
    "sac": bench_sac,
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jpg.bench",
        description="Time the project's hot paths and print medians (with targets) as a table.",
    )
    parser.add_argument(
        "which",
        nargs="*",
        default="all",
        choices=[*BENCHES, "all"],
        help="benchmarks to run, in that order (default all)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON {bench: {figure: value}}")
    parser.add_argument("--repeats", type=int, default=30, help="timed repeats per figure (default 30)")
    parser.add_argument(
        "--memory-resets",
        type=int,
        default=10_000,
        help="env: resets over which memory growth is measured (default 10,000, the target's count)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    _reference_options(
        parser,
        "torch",
        TORCH_SCRIPT,
        "the python of a venv with torch: run the PyTorch reference first, in the same run, "
        "and report gsp and ae as ratios to it (*_x_torch)",
    )
    _reference_options(
        parser,
        "sbx",
        SBX_SCRIPT,
        "the python of a venv with sbx (stable-baselines-jax): time its SAC updates first, in the same "
        "run, and report ours as a ratio to them (updates_x_sbx)",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help=(
            "env: also print where reset, push and grasp spend their time (steps, IK, camera); "
            "gsp: where one observation's time goes; ae: where a training step's (JAX's profiler)"
        ),
    )
    parser.add_argument(
        "--sync-dispatch",
        action="store_true",
        help="run every benchmark with JAX's CPU client dispatching synchronously (README: lowest latency)",
    )
    parser.add_argument(
        "--one-core",
        action="store_true",
        help="pin the process to one CPU first (jpg.bench.one_core, as taskset -c would; README: batch-1 latency)",
    )
    return parser


def _reference_options(parser: argparse.ArgumentParser, name: str, script: Path, help: str) -> None:
    """``--NAME PYTHON`` and ``--NAME-script PATH`` for an outside reference (jpg.bench.reference)."""
    parser.add_argument(f"--{name}", metavar="PYTHON", help=help)
    parser.add_argument(
        f"--{name}-script", type=Path, default=script, help=f"the {name} reference script (default {script})"
    )


def _print_env_profile(repeats: int) -> None:
    """``--profile`` with ``env``: each primitive's time by what it spends it on."""
    parts = {
        "physics steps": "steps",
        "inverse kinematics": "IK",
        "camera": "camera",
        "other PyBullet calls": "other calls",
        "Python around them": "Python",
    }
    print(f"\n# where the env's primitives spend their time (shares of {repeats} calls of each)")
    print(f"{'':6s} {'ms':>6s} " + " ".join(f"{v:>11s}" for v in parts.values()) + "  steps/call  IK solves/call")
    for name, f in profile_env(repeats).items():
        shares = " ".join(f"{100 * f[p + ' share']:10.1f}%" for p in parts)
        print(f"{name:6s} {f['ms']:6.1f} {shares}  {f['steps']:10.0f}  {f['ik_solves']:14.1f}")


def _print_ae_profile() -> None:
    """``--profile`` with ``ae``: the largest XLA ops of one training step, with their shapes."""
    print("\n# one autoencoder training step under JAX's profiler (ms per step, largest XLA ops)")
    for ms, op, shape, origin in profile_ae():
        print(f"{ms:8.2f}  {op[:28]:28s} {shape[:24]:24s} {origin[-60:]}")


def _print_profile() -> None:
    """``--profile``: the largest events of one observation, then which threads work."""
    print("\n# one observation under JAX's profiler (microseconds per call, largest events)")
    for name, us in profile_gsp():
        print(f"{us:10.1f}  {name[:80]}")
    for own, client in ((True, "the predictor's own CPU client"), (False, "JAX's CPU client")):
        use = thread_use_gsp(own_client=own)
        wall = use[0]["wall_us_per_call"]
        print(f"\n# one observation on {client}: which threads work (no profiler; {wall:.0f} us per call)")
        for g in use:
            print(
                f"{g['group']:>15s} ({g['threads']:2d} threads): {g['cpu_us_per_call']:7.1f} us CPU, "
                f"{g['wakeups_per_call']:5.2f} wake-ups"
            )


def main(argv: list[str] | None = None) -> int:
    import json

    args = _parser().parse_args(argv)
    try:  # a path that cannot be written fails now, not after minutes of benchmarks
        out = open(args.json, "w") if args.json else None
    except OSError as e:
        print(f"error: --json {args.json}: {e.strerror}", file=sys.stderr)
        return 2
    if args.sync_dispatch:
        sync_dispatch()
    if args.one_core:
        one_core()
    which = [args.which] if isinstance(args.which, str) else args.which
    names = list(BENCHES) if "all" in which else list(dict.fromkeys(which))
    ref = run_torch_reference(args.torch, args.torch_script, args.repeats) if args.torch else None
    sbx = run_sbx_reference(args.sbx, args.sbx_script, args.repeats) if args.sbx and "sac" in names else None
    results = {}
    for name in names:
        kwargs = {"memory_resets": args.memory_resets} if name == "env" else {}
        results[name] = BENCHES[name](repeats=args.repeats, progress=not args.no_progress, **kwargs)
    if ref is not None:
        torch_ratios(results, ref)
    if sbx is not None:
        sbx_ratios(results, sbx)
    print(f"# jpg.bench on {platform.node()} ({os.cpu_count()} CPUs, Python {platform.python_version()})")
    print(_table(results))
    if args.profile and "env" in names:
        _print_env_profile(args.repeats)
    if args.profile and "gsp" in names:
        _print_profile()
    if args.profile and "ae" in names:
        _print_ae_profile()
    if out is not None:
        with out:
            json.dump(results, out, indent=2)
        print(f"wrote {args.json}")
    return 0
