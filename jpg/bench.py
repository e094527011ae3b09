"""Benchmarks: ``python -m jpg.bench [env|collect|ae|gsp|sac|all] [--json FILE]``.

Each benchmark prints a table of medians over repeats (these machines are shared and
noisy: trust medians and ratios measured in one run, not single timings) and returns
``{figure: value}`` with the unit in the figure's name. ``--json`` writes
``{bench: {figure: value}}``.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jpg
from jpg import autoencoder as ae
from jpg import replay, rollout
from jpg.data import CollectConfig, collect
from jpg.executor import Executor, RunConfig
from jpg.predictor import random_predictor
from jpg.progress import bar as progress_bar
from jpg.recipe import load_recipe
from jpg.sac import SAC, SACConfig, transition_example
from jpg.sim.env import PushGraspEnv

TARGETS = {
    "env": {"reset_floors": 0.8, "push_floors": 1.0, "grasp_floors": 1.0, "memory_growth_mb": 20.0},
    "collect": {"grasps_per_s_2_workers": 12.0, "ray_over_local_pct": 90.0, "ray_start_s": 10.0},
    "ae": {"train_samples_per_s": 200.0, "train_x_torch": 1.3},
    "gsp": {
        "one_observation_ms": 1.0,
        "batch256_observations_per_s": 2000.0,
        "one_observation_x_torch": 2.5,
        "batch256_x_torch": 1.5,
    },
    "sac": {"updates_per_s": 150.0, "sequential_loop_overhead_pct": 10.0, "overlapped_loop_overhead_pct": 10.0},
}

HIGHER_IS_BETTER = {"ray_over_local_pct"}  # besides every "_per_s" and "_x_torch" figure
# the PyTorch reference (README: "Speed"), run by --torch PYTHON in the same sitting
TORCH_SCRIPT = Path(__file__).resolve().parents[2] / "shared" / "ref" / "torch_gsp.py"
# JAX's CPU client without async dispatch. A config flag, not an environment variable: JAX
# ignores JAX_CPU_ENABLE_ASYNC_DISPATCH, and the flag counts only if set before the backend starts.
SYNC_DISPATCH = "jax_cpu_enable_async_dispatch"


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
    return float(np.median(samples) * 1000) if samples else float("nan")


FLOOR_STEPS = 240  # one simulated second at 240 Hz


def _floor_s(env) -> float:
    """One *floor*: the time of ``FLOOR_STEPS`` bare ``stepSimulation`` calls and one
    observation capture on ``env``'s own client (a scene at rest, nothing else)."""
    pb = env.world.pb
    t0 = time.perf_counter()
    for _ in range(FLOOR_STEPS):
        pb.stepSimulation()
    env.world.capture()
    return time.perf_counter() - t0


def bench_env(repeats: int = 30, memory_resets: int = 10_000, progress: bool = True) -> dict[str, float]:
    """Reset (drop + settle), push, grasp, observation capture and render times, each also
    in *floors* (:func:`_floor_s`, timed on a second env holding the same scene right after
    the primitive it divides; the median of those paired ratios); memory growth of one env
    over ``memory_resets`` resets."""
    import gymnasium as gym

    env = gym.make(jpg.ENV_ID, render_mode="rgb_array").unwrapped
    floor_env = PushGraspEnv()
    rng = np.random.default_rng(0)
    t = {k: [] for k in ("reset", "push", "grasp", "capture", "render", "floor")}
    ratio = {k: [] for k in ("reset", "push", "grasp")}

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        t[name].append(time.perf_counter() - t0)
        floor = _floor_s(floor_env)
        t["floor"].append(floor)
        if name in ratio:
            ratio[name].append(t[name][-1] / floor)
        return out

    for i in progress_bar(range(repeats), desc="env: reset/push/grasp", progress=progress):
        seed = 10_000 + i
        floor_env.reset(seed=seed)
        timed("reset", lambda seed=seed: env.reset(seed=seed))
        point = rng.uniform(-1, 1, size=3).astype(np.float32)
        _, _, terminated, _, _ = timed("push", lambda point=point: env.step({"primitive": 0, "point": point}))
        timed("capture", env.world.capture)
        timed("render", env.render)
        if not terminated:
            timed("grasp", lambda: env.step({"primitive": 1, "point": np.zeros(3, np.float32)}))
    floor_env.close()
    # Memory: warm up, then count growth over many resets of the same env.
    for i in range(20):
        env.reset(seed=i)
    gc.collect()
    before = _rss_mb()
    for i in progress_bar(range(memory_resets), desc="env: memory over resets", progress=progress):
        env.reset(seed=20_000 + i)
    gc.collect()
    growth = _rss_mb() - before
    env.close()
    out = {f"{k}_ms": _median_ms(v) for k, v in t.items()}
    out |= {f"{k}_floors": float(np.median(v)) if v else float("nan") for k, v in ratio.items()}
    out |= {"memory_growth_mb": float(growth), "memory_resets": float(memory_resets), "repeats": float(repeats)}
    return out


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


def bench_ae(repeats: int = 30, progress: bool = True) -> dict[str, float]:
    """Autoencoder training throughput at batch 128 on 64 x 64 observations (one jitted step)."""
    cfg = ae.AEConfig(batch_size=128)
    model = ae.make_model(cfg, (64, 64))
    tx = ae.make_optimizer(cfg, 1000)
    state = ae.init_state(cfg, model, tx)
    step = ae.make_train_step(cfg, model, tx, eye_height_m=0.6)
    rgb, depth, mask, label = _fake_batch(128)
    for _ in range(3):  # compile and warm up
        state, m = step(state, rgb, depth, mask, label)
    jax.block_until_ready(m["loss"])
    times = []
    for _ in range(max(repeats // 3, 5)):
        t0 = time.perf_counter()
        state, m = step(state, rgb, depth, mask, label)
        jax.block_until_ready(m["loss"])
        times.append(time.perf_counter() - t0)
    return {"train_step_ms": _median_ms(times), "train_samples_per_s": 128 / float(np.median(times))}


def _fake_batch(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.6, (n, 64, 64)).astype(np.float32)
    mask = (rng.random((n, 64, 64)) < 0.02).astype(np.uint8)
    return rgb, depth, mask, rng.integers(0, 2, n).astype(np.float32)


SPACED_MS = 5.0  # the gap between calls of the "spaced" latency, as in a control loop


def _gsp_one_observation_ms(repeats: int = 30, pred=None, own_client: bool = True) -> dict[str, float]:
    """Median ms of ``jpg.load_gsp``'s predictor (default: random weights, ``own_client`` as
    given) on one observation: calls back to back (``one_observation_ms``), and ``SPACED_MS``
    apart (``..._spaced_ms``)."""
    pred = pred or random_predictor(own_client=own_client)
    rgb, depth, mask, _ = _fake_batch(256)
    for i in range(20):
        pred(rgb[i], depth[i], mask[i])
    out = {}
    for name, gap, n in (
        ("one_observation_ms", 0.0, max(repeats * 10, 100)),
        ("one_observation_spaced_ms", SPACED_MS, max(repeats * 3, 30)),
    ):
        one = []
        for i in range(n):
            if gap:
                time.sleep(gap / 1000)
            j = i % 256
            t0 = time.perf_counter()
            pred(rgb[j], depth[j], mask[j])
            one.append(time.perf_counter() - t0)
        out[name] = _median_ms(one)
    return out


def bench_gsp(repeats: int = 30, progress: bool = True) -> dict[str, float]:
    """``jpg.load_gsp``'s predictor (input checks, alignment, encoder and MLP): latency of
    one observation and throughput at batch 256. Random weights: the cost is the same.

    The latency is measured with calls back to back and ``SPACED_MS`` apart (``_spaced``: a
    control loop's pattern, in which an idle worker thread must be woken): as the package
    runs it (``one_observation_ms``: on its own CPU client, :func:`jpg.predictor.own_cpu_device`),
    on JAX's client as it runs by default (``_jax_client``), and on JAX's client in a child
    process that runs it without async dispatch (``_sync``:
    ``jax.config.update("jax_cpu_enable_async_dispatch", False)`` before JAX's first
    computation; :func:`sync_dispatch` refuses if it cannot).
    """
    pred = random_predictor()
    rgb, depth, mask, _ = _fake_batch(256)
    pred(rgb, depth, mask)
    out = _gsp_one_observation_ms(repeats, pred)
    on_jax = _gsp_one_observation_ms(repeats, own_client=False)
    out["one_observation_jax_client_ms"] = on_jax["one_observation_ms"]
    out["one_observation_spaced_jax_client_ms"] = on_jax["one_observation_spaced_ms"]
    batch = []
    for _ in range(max(repeats // 3, 5)):
        t0 = time.perf_counter()
        pred(rgb, depth, mask)
        batch.append(time.perf_counter() - t0)
    out["batch256_ms"] = _median_ms(batch)
    out["batch256_observations_per_s"] = 256 / float(np.median(batch))
    # sync_dispatch() raises in the child if the flag cannot take, and check=True passes that on
    code = (
        "import json\n"
        "from jpg.bench import _gsp_one_observation_ms as f, sync_dispatch\n"
        f"sync_dispatch(); print(json.dumps(f({int(repeats)}, own_client=False)))"
    )
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    sync = json.loads(child.stdout.strip().splitlines()[-1])
    out["one_observation_sync_ms"] = sync["one_observation_ms"]
    out["one_observation_spaced_sync_ms"] = sync["one_observation_spaced_ms"]
    return out


def profile_gsp(calls: int = 300, top: int = 25) -> list[tuple[str, float]]:
    """Where one observation's time goes: ``(event, microseconds per call)`` from JAX's
    profiler over ``calls`` back-to-back calls of the predictor, the ``top`` largest (XLA's
    kernels by their fusion names, and the runtime's own events). Under the profiler every
    event takes longer than without it; read the shares, not the sums."""
    import collections
    import gzip

    pred = random_predictor()
    rgb, depth, mask, _ = _fake_batch(1)
    for _ in range(100):
        pred(rgb[0], depth[0], mask[0])
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(calls):
                pred(rgb[0], depth[0], mask[0])
        (trace,) = Path(tmp).rglob("*.trace.json.gz")
        events = json.loads(gzip.open(trace).read())["traceEvents"]
    total: dict[str, float] = collections.defaultdict(float)
    for e in events:
        if e.get("ph") == "X" and "dur" in e and not e["name"].startswith(("$profiler", "$contextlib")):
            total[e["name"]] += e["dur"] / calls
    return sorted(total.items(), key=lambda kv: -kv[1])[:top]


POOL_THREAD = "tf_XLAEigen"  # the name XLA:CPU gives its intra-op pool's threads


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


def thread_use_gsp(calls: int = 1000, own_client: bool = True) -> list[dict]:
    """:func:`thread_use` of the predictor on one observation (random weights), on its own
    CPU client (the package's default) or on JAX's."""
    pred = random_predictor(own_client=own_client)
    rgb, depth, mask, _ = _fake_batch(1)
    for _ in range(100):
        pred(rgb[0], depth[0], mask[0])
    return thread_use(lambda: pred(rgb[0], depth[0], mask[0]), calls)


def run_torch_reference(python: str, script: Path = TORCH_SCRIPT) -> dict:
    """The PyTorch reference's JSON (``script`` run by ``python``, a venv with torch)."""
    if not Path(script).is_file():
        raise FileNotFoundError(f"no PyTorch reference at {script}: pass --torch-script PATH")
    proc = subprocess.run([python, str(script), "--no-compile"], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"the PyTorch reference failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def torch_ratios(results: dict[str, dict[str, float]], ref: dict) -> None:
    """Add the PyTorch reference's figures and our speed-up over them (``*_x_torch``, > 1:
    we are faster) to ``results``, in place, for the benches that ran."""
    if "gsp" in results:
        g = results["gsp"]
        t1, t256 = ref["gsp_latency_b1"]["ms"], ref["gsp_throughput_b256"]["images_per_s"]
        g |= {"torch_one_observation_ms": t1, "torch_batch256_observations_per_s": t256}
        g["one_observation_x_torch"] = t1 / g["one_observation_ms"]
        g["one_observation_sync_x_torch"] = t1 / g["one_observation_sync_ms"]
        if "one_observation_jax_client_ms" in g:
            g["one_observation_jax_client_x_torch"] = t1 / g["one_observation_jax_client_ms"]
        g["batch256_x_torch"] = g["batch256_observations_per_s"] / t256
    if "ae" in results:
        a, t = results["ae"], ref["train_b128"]["samples_per_s"]
        a |= {"torch_train_samples_per_s": t, "train_x_torch": a["train_samples_per_s"] / t}


def bench_sac(repeats: int = 30, progress: bool = True) -> dict[str, float]:
    """SAC updates/s ([256, 256], batch 256, observation 129, action 3): one update per jitted
    call, and 10 per call in a ``lax.scan`` (``updates_per_s``). Then the whole training loop
    at the default recipe's updates per push (jitted chunks of ticks, env through
    ``io_callback``, encoder + GSP + the updates), run both ways, their chunks alternating:
    ``sequential`` (each push's updates after it) and ``overlapped`` (``overlap_env``: while
    it). ``*_loop_overhead_pct`` is what the loop adds to the time spent inside the env,
    ``*_loop_ms_per_push`` its wall time per push (resets and grasps included), and
    ``bare_push_ms`` the env's push alone. Untrained encoder and GSP weights (the cost is
    the same); tau > 1 so every episode makes 5 pushes. ``update_gflop`` is one update's
    floating-point work as XLA counts it, ``update_gflop_per_s`` the rate one update per call
    ran at: with them, the least time the recipe's updates can add to a push in sequence."""
    agent = SAC(SACConfig(), 129, 3)
    state = agent.init(jax.random.PRNGKey(0))
    buf = replay.init(10_000, transition_example(129, 3))
    rng = np.random.default_rng(0)
    data = {
        "obs": rng.normal(size=(10_000, 129)).astype(np.float32),
        "action": rng.uniform(-1, 1, (10_000, 3)).astype(np.float32),
        "reward": rng.normal(size=10_000).astype(np.float32),
        "next_obs": rng.normal(size=(10_000, 129)).astype(np.float32),
        "done": np.zeros(10_000, np.float32),
    }
    buf = replay.Replay(
        {k: jnp.asarray(v) for k, v in data.items()}, jnp.asarray(0, jnp.int32), jnp.asarray(10_000, jnp.int32)
    )
    out = {}
    for k, name in ((1, "updates_per_s_1_per_call"), (10, "updates_per_s")):
        fn = jax.jit(lambda s, b, key, k=k: agent.update_many(s, b, key, k))
        key = jax.random.PRNGKey(1)
        state, _ = fn(state, buf, key)
        jax.block_until_ready(state)
        times = []
        for i in range(max(repeats // (2 if k > 1 else 1), 5)):
            key = jax.random.fold_in(key, i)
            t0 = time.perf_counter()
            state, m = fn(state, buf, key)
            jax.block_until_ready(state)
            times.append((time.perf_counter() - t0) / k)
        out[name] = 1.0 / float(np.median(times))
        if k == 1:  # XLA's own count of one update's floating-point work, and the rate it ran at
            cost = fn.lower(state, buf, key).compile().cost_analysis()
            flops = (cost[0] if isinstance(cost, list) else cost or {}).get("flops")
            if flops:
                out["update_gflop"] = flops / 1e9
                out["update_gflop_per_s"] = flops / 1e9 * out[name]

    env = PushGraspEnv()
    pushes = []
    for i in range(max(repeats // 3, 5)):
        env.reset(seed=900_000 + i)
        t0 = time.perf_counter()
        env.step({"primitive": 0, "point": np.array([0.5, 0.0, 0.0], np.float32)})
        pushes.append(time.perf_counter() - t0)
    out["bare_push_ms"] = _median_ms(pushes)
    env.close()
    recipe_sac = load_recipe("train/default.toml").sac  # the loop as the default recipe runs it
    pred = random_predictor()
    enc, prob = pred.pure_functions()
    loops = {}  # the sequential and the overlapped loop, their chunks alternating
    for name in ("sequential", "overlapped"):
        cfg = rollout.SACStageConfig(
            tau_threshold=1.01,
            chunk_ticks=12,
            overlap_env=name == "overlapped",
            agent=replace(recipe_sac.agent, buffer_size=2000, learning_starts=0),
        )
        host = rollout.PushHost(PushGraspEnv(), 900_000, cfg.max_pushes)
        policy = rollout.make_policy(cfg, 128)
        chunk = rollout.make_chunk(cfg, policy, host, enc, prob)
        carry = rollout.init_carry(cfg, policy.agent, 128, jax.random.PRNGKey(0))
        carry = chunk(carry, pred.ae_params, pred.gsp_params)  # compile + first scene
        int(carry.env_steps)
        loops[name] = {"chunk": chunk, "carry": carry, "host": host, "ratios": [], "per_push": []}
    for _ in range(max(repeats // 6, 3)):
        for lp in loops.values():
            host = lp["host"]
            e0, n0 = host.env_seconds, int(lp["carry"].env_steps)
            t0 = time.perf_counter()
            lp["carry"] = lp["chunk"](lp["carry"], pred.ae_params, pred.gsp_params)
            n1 = int(lp["carry"].env_steps)
            wall = time.perf_counter() - t0
            lp["ratios"].append(wall / (host.env_seconds - e0))
            lp["per_push"].append(wall / max(n1 - n0, 1))
    out["loop_updates_per_push"] = float(recipe_sac.agent.updates_per_step)
    for name, lp in loops.items():
        lp["host"].env.close()
        out[f"{name}_loop_ms_per_push"] = 1000 * float(np.median(lp["per_push"]))
        out[f"{name}_loop_overhead_pct"] = 100 * (float(np.median(lp["ratios"])) - 1)
    return out


BENCHES: dict[str, Callable[..., dict[str, float]]] = {
    "env": bench_env,
    "collect": bench_collect,
    "ae": bench_ae,
    "gsp": bench_gsp,
    "sac": bench_sac,
}


def _table(results: dict[str, dict[str, float]]) -> str:
    lines = [f"{'bench':<8} {'figure':<30} {'value':>12} {'target':>10}  ok", "-" * 68]
    for bench, figures in results.items():
        for name, value in figures.items():
            target = TARGETS.get(bench, {}).get(name)
            if target is None:
                t, ok = "", ""
            else:
                higher = "_per_s" in name or name.endswith("_x_torch") or name in HIGHER_IS_BETTER
                t = f"{'>=' if higher else '<='}{target:g}"
                ok = "yes" if (value >= target if higher else value <= target) else "NO"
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
        "--memory-resets",
        type=int,
        default=10_000,
        help="env: resets over which memory growth is measured (default 10,000, the target's count)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument(
        "--torch",
        metavar="PYTHON",
        help="the python of a venv with torch: run the PyTorch reference first, in the same sitting, "
        "and report gsp and ae as ratios to it (*_x_torch)",
    )
    parser.add_argument(
        "--torch-script", type=Path, default=TORCH_SCRIPT, help=f"the reference script (default {TORCH_SCRIPT})"
    )
    parser.add_argument(
        "--profile", action="store_true", help="gsp: also print where one observation's time goes (JAX's profiler)"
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
    args = parser.parse_args(argv)
    try:  # a path that cannot be written fails now, not after minutes of benchmarks
        out = open(args.json, "w") if args.json else None
    except OSError as e:
        print(f"error: --json {args.json}: {e.strerror}", file=sys.stderr)
        return 2
    if args.sync_dispatch:
        sync_dispatch()
    if args.one_core:
        one_core()
    names = list(BENCHES) if args.which == "all" else [args.which]
    ref = run_torch_reference(args.torch, args.torch_script) if args.torch else None
    results = {}
    for name in names:
        kwargs = {"memory_resets": args.memory_resets} if name == "env" else {}
        results[name] = BENCHES[name](repeats=args.repeats, progress=not args.no_progress, **kwargs)
    if ref is not None:
        torch_ratios(results, ref)
    print(f"# jpg.bench on {platform.node()} ({os.cpu_count()} CPUs, Python {platform.python_version()})")
    print(_table(results))
    if args.profile:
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
    if out is not None:
        with out:
            json.dump(results, out, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
