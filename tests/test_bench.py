"""The benchmarks' figures: present, consistent with one another, and of what they claim to time.

Timings themselves are the benchmarks' business (python -m jpg.bench), not the tests'.
"""

import json
import math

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
    assert set(f) == {"one_observation_ms", "batch256_ms", "batch256_observations_per_s"}
    # a batch of 256 takes longer than one observation, and less than 256 single calls
    assert f["one_observation_ms"] < f["batch256_ms"] < 256 * f["one_observation_ms"]


def test_sac_bench_reports_every_figure(tmp_path):
    out = tmp_path / "s.json"
    assert bench.main(["sac", "--repeats", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["sac"]
    assert set(f) == {
        "updates_per_s_1_per_call",
        "updates_per_s",
        "bare_push_ms",
        "loop_updates_per_push",
        "loop_ms_per_push",
        "loop_overhead_pct",
    }
    assert f["loop_updates_per_push"] == load_recipe("train/default.toml").sac.agent.updates_per_step
    # the env's time is part of the loop's wall time, so the loop adds a non-negative share
    assert f["loop_overhead_pct"] >= 0
    assert f["loop_ms_per_push"] > 0.5 * f["bare_push_ms"] > 0
    assert f["updates_per_s"] > 0 and f["updates_per_s_1_per_call"] > 0
