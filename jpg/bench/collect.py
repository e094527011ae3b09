"""The collect stage on the executors: labelled grasps per second, local and on Ray."""

from __future__ import annotations

import importlib.util
import tempfile
import time
from pathlib import Path

from jpg.data import CollectConfig, collect
from jpg.executor import Executor, RunConfig


def bench_collect(repeats: int = 30, progress: bool = True, attempts: int | None = None) -> dict[str, float]:
    """Labelled grasps per second of the collect stage with 1 and 2 local worker processes
    (process start-up included: it is part of what a user waits for), and with Ray on 2
    CPUs of this machine when Ray is installed: its start-up (``ray_start_s``) apart, its
    workers' start-up included, and its rate as a share of the local pool's."""
    n = attempts or max(2 * repeats, 8)
    out = {}
    runs = [("local", 1), ("local", 2)]
    if importlib.util.find_spec("ray") is not None:
        runs.append(("ray", 2))
    for kind, workers in runs:
        with tempfile.TemporaryDirectory() as tmp, Executor(RunConfig(executor=kind, workers=workers)) as ex:
            if kind == "ray":
                t0 = time.perf_counter()
                ex.ray()
                out["ray_start_s"] = time.perf_counter() - t0
            cfg = CollectConfig(num_attempts=n, shard_size=max(n // 8, 1))
            t0 = time.perf_counter()
            collect(cfg, Path(tmp), progress=progress, executor=ex)
            rate = n / (time.perf_counter() - t0)
        prefix = "ray_" if kind == "ray" else ""
        out[f"{prefix}grasps_per_s_{workers}_worker{'s' if workers > 1 else ''}"] = rate
    if "ray_grasps_per_s_2_workers" in out:
        out["ray_over_local_pct"] = 100 * out["ray_grasps_per_s_2_workers"] / out["grasps_per_s_2_workers"]
    out["attempts"] = float(n)
    return out
