"""The benchmarks' figures: present, consistent with one another, and of what they claim to time.

Timings themselves are the benchmarks' business (python -m jpg.bench), not the tests'.
"""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jpg import bench
from jpg.recipe import load_recipe


def test_env_bench_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["env", "--repeats", "3", "--memory-resets", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["env"]
    for name in ("reset", "push", "grasp"):
        assert f[f"{name}_ms"] > 0 and f[f"{name}_floors"] > 0 and math.isfinite(f[f"{name}_floors"])
        # every primitive ends with an observation, so it costs more than the capture alone
        assert f[f"{name}_ms"] > f["capture_ms"] > 0
    # a floor simulates 240 steps with the scene and captures once: more than one capture
    assert f["floor_ms"] > f["capture_ms"]
    assert f["memory_resets"] == 3 and math.isfinite(f["memory_growth_mb"])
    table = capsys.readouterr().out
    assert "push_floors" in table and "<=1" in table and "memory_growth_mb" in table


def test_gsp_bench_reports_consistent_figures(tmp_path):
    out = tmp_path / "b.json"
    assert bench.main(["gsp", "--repeats", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["gsp"]
    ones = {f"one_observation{s}_ms" for s in ("", "_sync", "_spaced", "_spaced_sync", "_jax_client")}
    ones.add("one_observation_spaced_jax_client_ms")
    assert set(f) == {"batch256_ms", "batch256_observations_per_s", *ones}
    # a batch of 256 takes longer than one observation, and less than 256 single calls
    assert f["one_observation_ms"] < f["batch256_ms"] < 256 * f["one_observation_ms"]
    assert all(0 < f[k] < f["batch256_ms"] for k in ones)


def test_sync_dispatch_refuses_once_the_backend_runs():
    """The flag is read when JAX's CPU client starts: setting it later would change nothing,
    so it is refused rather than reported as set (the gsp bench's child sets it first)."""
    import jax.numpy as jnp

    float(jnp.ones(()))  # the backend is running
    with pytest.raises(RuntimeError, match="already started"):
        bench.sync_dispatch()


def test_one_core_pins_before_jax_starts_and_refuses_after():
    """In a fresh interpreter: pinned to the CPU asked for, a CPU it may not use refused
    (nothing pinned), and once JAX's backend runs the call is refused."""
    allowed = sorted(os.sched_getaffinity(0))
    code = (
        "import os, jax.numpy as jnp\n"
        "from jpg import bench\n"
        "try:\n"
        "    bench.one_core(10**6)\n"
        "except ValueError as e:\n"
        "    assert 'not one this process may run on' in str(e)\n"
        f"assert sorted(os.sched_getaffinity(0)) == {allowed}\n"
        f"assert bench.one_core({allowed[-1]}) == {allowed[-1]}\n"
        f"assert os.sched_getaffinity(0) == {{{allowed[-1]}}}\n"
        "float(jnp.ones(()))\n"
        "try:\n"
        "    bench.one_core()\n"
        "except RuntimeError as e:\n"
        "    print('refused:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "refused: JAX's backend has already started" in out


def test_torch_reference_ratios_and_a_failing_reference(tmp_path):
    ref = {"gsp_latency_b1": {"ms": 2.0}, "gsp_throughput_b256": {"images_per_s": 1000.0}}
    ref["train_b128"] = {"samples_per_s": 300.0}
    script = tmp_path / "ref.py"
    script.write_text(f"import json\nprint('warming up')\nprint(json.dumps({ref!r}))\n")
    got = bench.run_torch_reference(sys.executable, script)
    assert got == ref
    results = {
        "gsp": {"one_observation_ms": 0.5, "one_observation_sync_ms": 0.4, "batch256_observations_per_s": 3000.0},
        "ae": {"train_samples_per_s": 450.0},
    }
    bench.torch_ratios(results, got)
    assert results["gsp"]["one_observation_x_torch"] == pytest.approx(4.0)  # 2.0 ms / 0.5 ms
    assert results["gsp"]["one_observation_sync_x_torch"] == pytest.approx(5.0)
    assert results["gsp"]["batch256_x_torch"] == pytest.approx(3.0)
    assert results["ae"]["train_x_torch"] == pytest.approx(1.5)
    assert "x_torch" in bench._table(results) and "NO" not in bench._table(results)  # 4.0 >= 2.5 etc.
    script.write_text("import sys\nsys.exit('no torch here')\n")
    with pytest.raises(RuntimeError, match="no torch here"):
        bench.run_torch_reference(sys.executable, script)
    with pytest.raises(FileNotFoundError, match="--torch-script"):
        bench.run_torch_reference(sys.executable, tmp_path / "missing.py")


def test_sac_bench_reports_every_figure(tmp_path):
    out = tmp_path / "s.json"
    assert bench.main(["sac", "--repeats", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["sac"]
    assert set(f) == {
        "updates_per_s_1_per_call",
        "updates_per_s",
        "bare_push_ms",
        "loop_updates_per_push",
        "sequential_loop_ms_per_push",
        "sequential_loop_overhead_pct",
        "overlapped_loop_ms_per_push",
        "overlapped_loop_overhead_pct",
        "update_gflop",
        "update_gflop_per_s",
    }
    # at least the two critics' forward products on a batch of 256 (132 -> 256 -> 256 -> 1)
    assert 2 * 256 * 2 * (132 * 256 + 256 * 256 + 256) / 1e9 < f["update_gflop"] < 10
    assert f["update_gflop_per_s"] == pytest.approx(f["update_gflop"] * f["updates_per_s_1_per_call"])
    assert f["loop_updates_per_push"] == load_recipe("train/default.toml").sac.agent.updates_per_step
    for loop in ("sequential", "overlapped"):
        # the env's time is part of the loop's wall time, so the loop adds a non-negative share
        assert f[f"{loop}_loop_overhead_pct"] >= 0
        assert f[f"{loop}_loop_ms_per_push"] > 0.5 * f["bare_push_ms"] > 0
    assert f["updates_per_s"] > 0 and f["updates_per_s_1_per_call"] > 0


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread_use reads Linux's /proc")
def test_thread_use_counts_the_calling_threads_work_and_sleeps():
    """A call that sleeps once is one wake-up of the calling thread; a call that computes in
    Python is CPU time of the calling thread; neither wakes XLA's pool."""
    sleepy = {g["group"]: g for g in bench.thread_use(lambda: time.sleep(0.001), calls=50)}
    assert 0.9 <= sleepy["calling thread"]["wakeups_per_call"] <= 1.5
    assert sleepy["calling thread"]["wall_us_per_call"] >= 1000
    assert sleepy["calling thread"]["cpu_us_per_call"] < 500  # asleep, not running, for most of the 1 ms
    busy = {g["group"]: g for g in bench.thread_use(lambda: sum(range(20_000)), calls=50)}
    assert busy["calling thread"]["cpu_us_per_call"] > 50
    assert busy["calling thread"]["wakeups_per_call"] < 0.5
    assert busy.get("XLA pool", {"cpu_us_per_call": 0.0})["cpu_us_per_call"] < 20
    assert sum(g["threads"] for g in busy.values()) == len(os.listdir("/proc/self/task"))


def test_gsp_profile_names_the_predictors_kernels():
    events = dict(bench.profile_gsp(calls=20, top=100))
    assert events and all(us > 0 for us in events.values())
    assert any(name.startswith("dot") for name in events)  # XLA's matrix products are in it
    assert not any(name.startswith("$profiler") for name in events)


def test_json_that_cannot_be_written_fails_before_any_benchmark(tmp_path, monkeypatch, capsys):
    from jpg import bench

    ran = []
    monkeypatch.setitem(bench.BENCHES, "env", lambda **kw: ran.append(1) or {})
    assert bench.main(["env", "--json", str(tmp_path / "no" / "such" / "dir" / "x.json")]) == 2
    assert not ran and "--json" in capsys.readouterr().err
