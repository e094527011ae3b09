"""The grasp-success predictor (``jpg.load_gsp``'s): latency, throughput, and where the time goes."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jpg.bench.common import _fake_batch, _median_ms
from jpg.bench.process import thread_use
from jpg.predictor import random_predictor

SPACED_MS = 5.0  # the gap between calls of the "spaced" latency, as in a control loop


def _predictor(configs: dict | None = None, own_client: bool = True):
    """Random weights; ``configs`` (``{"ae": {...}, "gsp": {...}}``, JSON-able, so that a child
    process can be given them) change the models' settings from their defaults."""
    from jpg.autoencoder import AEConfig
    from jpg.config import from_dict
    from jpg.gsp import GSPConfig

    configs = configs or {}
    ae_cfg = from_dict(AEConfig, configs["ae"]) if "ae" in configs else None
    gsp_cfg = from_dict(GSPConfig, configs["gsp"]) if "gsp" in configs else None
    return random_predictor(own_client=own_client, ae_cfg=ae_cfg, gsp_cfg=gsp_cfg)


def _gsp_one_observation_ms(
    repeats: int = 30, pred=None, own_client: bool = True, configs: dict | None = None
) -> dict[str, float]:
    """Median ms of ``jpg.load_gsp``'s predictor (default: random weights, ``own_client`` as
    given, the models' ``configs``) on one observation: calls back to back
    (``one_observation_ms``), and ``SPACED_MS`` apart (``..._spaced_ms``)."""
    pred = pred or _predictor(configs, own_client)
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


def bench_gsp(repeats: int = 30, progress: bool = True, configs: dict | None = None) -> dict[str, float]:
    """``jpg.load_gsp``'s predictor (input checks, alignment, encoder and MLP): latency of
    one observation and throughput at batch 256. Random weights: the cost is the same.

    The latency is measured with calls back to back and ``SPACED_MS`` apart (``_spaced``: a
    control loop's pattern, in which an idle worker thread must be woken): as the package
    runs it (``one_observation_ms``: on its own CPU client, :func:`jpg.xla_cpu.own_cpu_device`),
    on JAX's client as it runs by default (``_jax_client``), and on JAX's client in a child
    process that runs it without async dispatch (``_sync``:
    ``jax.config.update("jax_cpu_enable_async_dispatch", False)`` before JAX's first
    computation; :func:`jpg.bench.sync_dispatch` refuses if it cannot).

    ``configs`` (``{"ae": {...}, "gsp": {...}}``: AEConfig and GSPConfig fields) time models of
    other settings than the defaults (the tests run it on small ones).
    """
    configs = configs or {}
    pred = _predictor(configs)
    rgb, depth, mask, _ = _fake_batch(256)
    pred(rgb, depth, mask)
    out = _gsp_one_observation_ms(repeats, pred)
    on_jax = _gsp_one_observation_ms(repeats, own_client=False, configs=configs)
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
        "from jpg.bench.gsp import _gsp_one_observation_ms as f\n"
        "from jpg.bench.process import sync_dispatch\n"
        f"configs = json.loads({json.dumps(configs)!r})\n"
        f"sync_dispatch(); print(json.dumps(f({int(repeats)}, own_client=False, configs=configs)))"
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


def thread_use_gsp(calls: int = 1000, own_client: bool = True) -> list[dict]:
    """:func:`jpg.bench.thread_use` of the predictor on one observation (random weights), on
    its own CPU client (the package's default) or on JAX's."""
    pred = random_predictor(own_client=own_client)
    rgb, depth, mask, _ = _fake_batch(1)
    for _ in range(100):
        pred(rgb[0], depth[0], mask[0])
    return thread_use(lambda: pred(rgb[0], depth[0], mask[0]), calls)
