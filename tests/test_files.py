"""jpg.files: atomic durable writes, temporary names that carry their pid, stale leftovers,
the atomic exchange and the workdir lock."""

import json
import os
import subprocess
import sys

import pytest

from jpg import files


def test_a_write_that_fails_leaves_the_old_file_whole_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "r.json"
    files.write_json(target, {"a": 1})
    real = files.write_synced

    def half(path, data):
        real(path, data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(files, "write_synced", half)
    with pytest.raises(OSError, match="disk full"):
        files.write_json(target, {"a": 2, "b": list(range(100))})
    assert json.loads(target.read_text()) == {"a": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
    with pytest.raises(TypeError):  # a value JSON cannot hold fails before any file is touched
        files.write_json(target, {"a": object()})
    assert json.loads(target.read_text()) == {"a": 1}
    monkeypatch.undo()
    files.write_lines(tmp_path / "e.jsonl", ['{"x": 1}', '{"x": 2}'])
    assert (tmp_path / "e.jsonl").read_text() == '{"x": 1}\n{"x": 2}\n'


def test_temporary_names_carry_their_pid_and_only_dead_processes_leftovers_go(tmp_path):
    mine = files.tmp_name(tmp_path / "a.json")
    assert mine.parent == tmp_path and files.owner(mine) == os.getpid() and mine.name.startswith(".a.json.tmp-")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        for name in (f".b.json.tmp-x-{dead_pid}", f".c.json.tmp-x-{live.pid}", ".d.json.tmp-nopid"):
            (tmp_path / name).write_text("x")
        mine.write_text("x")
        gone = {p.name for p in files.remove_stale(tmp_path)}
        assert gone == {f".b.json.tmp-x-{dead_pid}", mine.name}  # a dead process's, and this one's own
        assert (tmp_path / f".c.json.tmp-x-{live.pid}").exists() and (tmp_path / ".d.json.tmp-nopid").exists()
    finally:
        live.kill()
        live.wait()


def test_exchange_swaps_two_folders_in_one_step(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f").write_text("a")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "f").write_text("b")
    if not files.exchange(tmp_path / "a", tmp_path / "b"):
        pytest.skip("no renameat2(RENAME_EXCHANGE) on this platform or filesystem")
    assert (tmp_path / "a" / "f").read_text() == "b" and (tmp_path / "b" / "f").read_text() == "a"
    with pytest.raises(OSError):
        files.exchange(tmp_path / "a", tmp_path / "missing")


def test_a_second_lock_on_a_busy_workdir_is_refused_naming_the_holder(tmp_path):
    with files.WorkdirLock(tmp_path / "w", "python -m jpg.train"):
        with pytest.raises(files.BusyError, match=rf"in use by another process \(pid {os.getpid()}, python -m jpg"):
            with files.WorkdirLock(tmp_path / "w"):
                pass
    with files.WorkdirLock(tmp_path / "w"):  # released: free again
        pass


def test_every_json_file_is_standard_null_for_nan_and_infinity_the_rest_kept(tmp_path):
    obj = {"psr": float("nan"), "ci": (float("-inf"), 0.5), "n": 3, "ok": [1.0, None, "a"], "t": True}
    path = files.write_json(tmp_path / "r.json", obj)
    back = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON: {c}"))
    assert back == {"psr": None, "ci": [None, 0.5], "n": 3, "ok": [1.0, None, "a"], "t": True}
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
