"""jpg.stop: SIGTERM stops a run as Ctrl-C does, and no worker outlives its driver."""

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from jpg import stop

DRIVER = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from jpg import stop
    from jpg.executor import Executor, RunConfig

    def init(out):
        (Path(out) / f"worker-{os.getpid()}").write_text("")

    def item(i):
        time.sleep(120)
        return i

    if __name__ == "__main__":
        try:
            with stop.terminate_as_interrupt(), Executor(RunConfig(workers=2)) as ex:
                for _ in ex.map(item, list(range(4)), init, (sys.argv[1],)):
                    pass
        except KeyboardInterrupt as e:
            line, code = stop.stopped_line(e, sys.argv[1])
            print(line, flush=True)
            sys.exit(code)
    """
)


def _alive(pid: int) -> bool:
    """Running (a zombie that nobody reaps, as under a container's init, counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _wait(cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_within_seconds_of_their_drivers_death(tmp_path, sig):
    """A driver with a pool of two busy workers is sent SIGTERM (it stops as on Ctrl-C: one
    line, exit code 143) or SIGKILL (it cannot react): either way its workers are gone
    within 5 s, not blocked for ever on a pipe nobody reads."""
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert _wait(lambda: len(list(out.glob("worker-*"))) == 2, 120), "the workers did not start"
        workers = [int(p.name.split("-")[1]) for p in out.glob("worker-*")]
        assert all(_alive(w) for w in workers)
        proc.send_signal(sig)
        code = proc.wait(30)
        assert _wait(lambda: not any(_alive(w) for w in workers), 5), "a worker outlived its driver"
    finally:
        proc.kill()
    if sig == signal.SIGTERM:
        assert code == 143 and "stopped (SIGTERM): what finished is saved in" in proc.stdout.read()
    else:
        assert code == -signal.SIGKILL


def test_the_stopped_line_names_the_signal_and_its_code():
    assert stop.stopped_line(stop.Terminated(), "runs/x") == (
        "stopped (SIGTERM): what finished is saved in runs/x; the same command resumes from it",
        143,
    )
    assert stop.stopped_line(KeyboardInterrupt(), "runs/x")[1] == 130
    before = signal.getsignal(signal.SIGTERM)  # whatever this process had (Ray installs its own)
    with stop.terminate_as_interrupt():
        with pytest.raises(stop.Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def _shards(workdir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((workdir / "data").glob("*.npz"))}


def test_sigterm_mid_collection_stops_the_stage_and_keeps_what_finished(tmp_path, smoke_workdir):
    """``python -m jpg.train`` sent SIGTERM once the collection has written a shard: exit 143,
    one line, no worker left, the stage not marked done, and every shard it wrote is that of
    the README's uninterrupted smoke run, byte for byte (a rerun then resumes from them, as
    tests/test_data.py's Ctrl-C test shows)."""
    repo = Path(__file__).resolve().parents[1]
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "jpg.train", "--recipe", "train/smoke.toml", "--stages", "collect", "--no-progress"]
    cmd += ["--workdir", str(wd)]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait(lambda: len(_shards(wd)) >= 1 or proc.poll() is not None, 240)
        assert proc.poll() is None, "the collection finished before it could be stopped"
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143 and "stopped (SIGTERM)" in err and "Traceback" not in err
    assert _wait(lambda: not any(_alive(int(c)) for c in children), 10)
    kept, full = _shards(wd), _shards(smoke_workdir)
    assert 1 <= len(kept) < len(full) and all(full[name] == digest for name, digest in kept.items())
    assert not (wd / "stages" / "collect.json").exists()
