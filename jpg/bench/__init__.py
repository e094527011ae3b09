"""Benchmarks: ``python -m jpg.bench [env|collect|ae|gsp|sac|all ...] [--json FILE]``.

Each benchmark prints a table of medians over repeats (these machines are shared and
noisy: trust medians and ratios measured in one run, not single timings) and returns
``{figure: value}`` with the unit in the figure's name. ``--json`` writes
``{bench: {figure: value}}``. ``--torch PYTHON`` first runs the project's PyTorch
reference (:mod:`jpg.bench.torch_reference`, a script for a venv with torch; jpg never
imports torch) and adds our speed-up over it (``*_x_torch``); ``--sbx PYTHON`` does the same
for the SAC updates with sbx (:mod:`jpg.bench.sbx_reference`, ``updates_x_sbx``).

One module per subject, every name importable from here:

- :mod:`jpg.bench.common`: the targets, medians, fake observations and the table;
- :mod:`jpg.bench.process`: synchronous dispatch, one core, which threads do the work;
- :mod:`jpg.bench.env`: the simulator (``bench_env``, ``profile_env``);
- :mod:`jpg.bench.collect`: the collect stage on the executors, local and Ray (``bench_collect``);
- :mod:`jpg.bench.ae`: autoencoder training (``bench_ae``, ``profile_ae``);
- :mod:`jpg.bench.gsp`: the grasp-success predictor (``bench_gsp``, ``profile_gsp``);
- :mod:`jpg.bench.sac`: SAC updates and the training loop (``bench_sac``);
- :mod:`jpg.bench.reference`: running the PyTorch and sbx references and the ratios to them;
- :mod:`jpg.bench.cli`: the command line (``main``, ``BENCHES``).
"""

from jpg.bench.ae import bench_ae, profile_ae
from jpg.bench.cli import BENCHES, main
from jpg.bench.collect import bench_collect
from jpg.bench.common import HIGHER_IS_BETTER, TARGETS, _fake_batch, _median_ms, _rss_mb, _table
from jpg.bench.env import FLOOR_STEPS, _floor_s, bench_env, profile_env
from jpg.bench.gsp import SPACED_MS, _gsp_one_observation_ms, bench_gsp, profile_gsp, thread_use_gsp
from jpg.bench.process import (
    POOL_THREAD,
    SYNC_DISPATCH,
    _before_jax_starts,
    _thread_counters,
    one_core,
    sync_dispatch,
    thread_use,
)
from jpg.bench.reference import (
    SBX_SCRIPT,
    TORCH_SCRIPT,
    run_sbx_reference,
    run_torch_reference,
    sbx_ratios,
    torch_ratios,
)
from jpg.bench.sac import bench_sac

__all__ = [
    "BENCHES",
    "FLOOR_STEPS",
    "HIGHER_IS_BETTER",
    "POOL_THREAD",
    "SPACED_MS",
    "SYNC_DISPATCH",
    "TARGETS",
    "SBX_SCRIPT",
    "TORCH_SCRIPT",
    "bench_ae",
    "bench_collect",
    "bench_env",
    "bench_gsp",
    "bench_sac",
    "main",
    "one_core",
    "profile_ae",
    "profile_env",
    "profile_gsp",
    "run_sbx_reference",
    "run_torch_reference",
    "sbx_ratios",
    "sync_dispatch",
    "thread_use",
    "thread_use_gsp",
    "torch_ratios",
]
# the private helpers stay importable from here too (tests and older scripts use them)
_PRIVATE = (
    _before_jax_starts,
    _fake_batch,
    _floor_s,
    _gsp_one_observation_ms,
    _median_ms,
    _rss_mb,
    _table,
    _thread_counters,
)
