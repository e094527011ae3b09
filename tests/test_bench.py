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
