import json

from jpg import bench


def test_env_bench_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["env", "--repeats", "2", "--memory-resets", "3", "--no-progress", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())["env"]
    for name in ("reset_ms", "push_ms", "grasp_ms", "capture_ms", "render_ms", "memory_growth_mb_500_resets"):
        assert name in figures
    for name in ("reset_ms", "push_ms", "capture_ms", "render_ms"):
        assert figures[name] > 0
    table = capsys.readouterr().out
    assert "reset_ms" in table and "<=100" in table


def test_gsp_bench_reports_consistent_figures(tmp_path):
    out = tmp_path / "b.json"
    assert bench.main(["gsp", "--repeats", "3", "--no-progress", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())["gsp"]
    assert set(figures) == {"one_observation_ms", "batch256_ms", "batch256_observations_per_s"}
    assert all(v > 0 for v in figures.values())
    # the throughput is the batch's own timing, not another figure's
    assert abs(figures["batch256_observations_per_s"] - 256_000 / figures["batch256_ms"]) < 1e-6 * 256_000


def test_sac_bench_reports_every_figure(tmp_path):
    out = tmp_path / "s.json"
    assert bench.main(["sac", "--repeats", "3", "--no-progress", "--json", str(out)]) == 0
    f = json.loads(out.read_text())["sac"]
    assert set(f) == {
        "updates_per_s_1_per_call",
        "updates_per_s",
        "bare_push_ms",
        "loop_ms_per_push",
        "loop_overhead_pct",
    }
    assert f["updates_per_s"] > 0 and f["bare_push_ms"] > 0 and f["loop_ms_per_push"] > 0
    assert f["loop_overhead_pct"] > -100  # the loop cannot take less time than the env inside it
