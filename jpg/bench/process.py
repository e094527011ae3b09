"""How this process runs JAX: synchronous dispatch, one core, and which threads do the work."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import jax

# JAX's CPU client without async dispatch. A config flag, not an environment variable: JAX
# ignores JAX_CPU_ENABLE_ASYNC_DISPATCH, and the flag counts only if set before the backend starts.
SYNC_DISPATCH = "jax_cpu_enable_async_dispatch"
POOL_THREAD = "tf_XLAEigen"  # the name XLA:CPU gives its intra-op pool's threads


def sync_dispatch() -> None:
    """Make JAX's CPU client run computations on the calling thread (no async dispatch).

    Only possible before JAX's first computation: the flag is read when the client starts.
    """
    _before_jax_starts("set jax_cpu_enable_async_dispatch")
    jax.config.update(SYNC_DISPATCH, False)


def _before_jax_starts(what: str) -> None:
    """Refuse a process-wide setting that JAX reads only when its backend starts."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(f"JAX's backend has already started: {what} before it does")


def one_core(cpu: int | None = None) -> int:
    """Pin this process to one CPU (``cpu``, default the lowest it may use now) before JAX
    starts, as ``taskset -c CPU`` would: XLA then sizes its thread pool for one core, and
    nothing is handed to another one. Batch-1 GSP latency drops by about a quarter here;
    batch throughput and training lose the second core (README, Benchmarks). Returns the CPU.

    Only possible before JAX's first computation (the pool is made when the client starts).
    """
    _before_jax_starts("pin the process (or use taskset)")
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if cpu is None else int(cpu)
    if cpu not in allowed:
        raise ValueError(f"CPU {cpu} is not one this process may run on; expected one of {allowed}")
    os.sched_setaffinity(0, {cpu})
    return cpu


def _thread_counters() -> dict[int, tuple[str, float, int]]:
    """``{thread id: (name, CPU seconds, voluntary context switches)}`` of this process's
    threads, from Linux's ``/proc/self/task`` (``schedstat``: nanoseconds run)."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        d = f"/proc/self/task/{tid}"
        try:
            name = Path(f"{d}/comm").read_text().strip()
            ran_ns = int(Path(f"{d}/schedstat").read_text().split()[0])
            status = Path(f"{d}/status").read_text().splitlines()
        except (FileNotFoundError, ProcessLookupError):  # the thread ended meanwhile
            continue
        switches = next(int(line.split()[1]) for line in status if line.startswith("voluntary_ctxt_switches"))
        out[int(tid)] = (name, ran_ns / 1e9, switches)
    return out


def thread_use(fn: Callable[[], object], calls: int = 1000) -> list[dict]:
    """Which of this process's threads do the work of ``fn()``: over ``calls`` calls, per
    group of threads (the calling one; XLA's thread pool, ``POOL_THREAD``; every other),
    their count, CPU microseconds per call and *wake-ups* per call (voluntary context
    switches: each is a sleep and a wake-up, the hand-off whose cost on this machine is
    described in the README's Benchmarks), and the wall microseconds per call (the same
    in every group). Linux only (``/proc/self/task``)."""
    if not Path("/proc/self/task").is_dir():
        raise RuntimeError("thread_use reads Linux's /proc/self/task, which this system does not have")
    import threading

    me = threading.get_native_id()
    before = _thread_counters()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    wall_us = (time.perf_counter() - t0) * 1e6 / calls
    after = _thread_counters()
    groups: dict[str, dict] = {}
    for tid, (name, cpu, switches) in after.items():
        cpu0, sw0 = before.get(tid, (name, 0.0, 0))[1:]
        group = "calling thread" if tid == me else ("XLA pool" if name == POOL_THREAD else "other threads")
        g = groups.setdefault(
            group,
            {
                "group": group,
                "threads": 0,
                "cpu_us_per_call": 0.0,
                "wakeups_per_call": 0.0,
                "wall_us_per_call": wall_us,
            },
        )
        g["threads"] += 1
        g["cpu_us_per_call"] += (cpu - cpu0) * 1e6 / calls
        g["wakeups_per_call"] += (switches - sw0) / calls
    order = ("calling thread", "XLA pool", "other threads")
    return [groups[k] for k in order if k in groups]
