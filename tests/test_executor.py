"""The local executor: a worker that cannot start, or keeps dying, ends the map with its error
(a process pool left alone replaces such a worker for ever); one death loses nothing."""

import os
import time
from pathlib import Path

import pytest

from jpg.executor import LOCAL_RETRIES, Executor, RunConfig, WorkerError, pack, unpack


def _square(x):
    return x * x


def _init_raises(path):
    raise FileNotFoundError(f"no ae checkpoint under {path}")


def _die_once(item):
    flag, x = item
    if flag is not None and not os.path.exists(flag):
        Path(flag).touch()
        os._exit(3)  # as a kill or a crash in C would: no exception, the process is gone
    return x * x


def _always_die(x):
    os._exit(3)


@pytest.mark.parametrize("kind, workers", [("local", 1), ("local", 2), ("inline", 0)])
def test_an_initializer_that_raises_ends_the_map_with_its_error(kind, workers):
    t0 = time.perf_counter()
    with pytest.raises(WorkerError) as e, Executor(RunConfig(executor=kind, workers=workers)) as ex:
        list(ex.map(_square, list(range(6)), _init_raises, ("/nowhere/ae",)))
    assert time.perf_counter() - t0 < 60  # seconds of spawning, not a pool replacing workers for ever
    msg = str(e.value)
    assert "could not start" in msg and "FileNotFoundError: no ae checkpoint under /nowhere/ae" in msg
    assert "_init_raises" in msg  # the worker's traceback comes with it


@pytest.mark.parametrize("ordered", [True, False])
def test_a_worker_that_dies_once_loses_nothing(tmp_path, ordered):
    items = [(str(tmp_path / "died") if i == 2 else None, i) for i in range(5)]
    with Executor(RunConfig(workers=2)) as ex:
        out = list(ex.map(_die_once, items, ordered=ordered))
    assert (tmp_path / "died").exists()  # it did die
    assert (out if ordered else sorted(out)) == [i * i for i in range(5)]


_INITS = []


def _record_init(tag):
    _INITS.append((tag, os.getpid()))


def test_inline_runs_here_in_order_with_init_once_per_map():
    _INITS.clear()
    with Executor(RunConfig(executor="inline")) as ex:
        assert ex.workers(100) == 1 and ex.shares_filesystem
        assert list(ex.map(_square, [3, 1, 2], _record_init, ("a",), ordered=False)) == [9, 1, 4]
        assert list(ex.map(_square, [5], _record_init, ("b",))) == [25]
    assert _INITS == [("a", os.getpid()), ("b", os.getpid())]  # this process, once per map


_SEEN = {"inits": 0}


def _count_init(tag):
    _SEEN["inits"] += 1
    _SEEN["tag"] = tag


def _who(x):
    """Which worker ran ``x``, how many times it ran an initializer, and with what."""
    time.sleep(0.05)  # so that both workers take items
    return os.getpid(), _SEEN["inits"], _SEEN["tag"], x


def _ended(pid: int) -> bool:
    """Whether process ``pid`` has ended: gone, or a zombie not yet reaped (Linux's /proc)."""
    try:
        os.kill(pid, 0)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (ProcessLookupError, FileNotFoundError):
        return True


def _gone(pids, timeout_s: float = 10.0) -> bool:
    """Whether every process of ``pids`` ends within ``timeout_s`` (a stopped one takes a moment)."""
    deadline = time.monotonic() + timeout_s
    while not all(_ended(p) for p in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_the_next_map_with_the_same_init_runs_on_the_idle_workers_and_any_other_stops_them():
    with Executor(RunConfig(workers=2)) as ex:
        first = list(ex.map(_who, list(range(6)), _count_init, ("a",)))
        again = list(ex.map(_who, list(range(4)), _count_init, ("a",)))  # equal init_args: the same workers
        pids = {r[0] for r in first}
        assert [r[3] for r in again] == list(range(4)) and {r[0] for r in again} <= pids
        assert all(r[1] == 1 and r[2] == "a" for r in first + again)  # each worker ran its init once
        other = list(ex.map(_who, [0, 1], _count_init, ("b",)))  # other init_args: new workers
        assert not {r[0] for r in other} & pids and all(r[1:3] == (1, "b") for r in other)
        assert _gone(pids)  # the first map's workers were stopped, not left idle
        stopped = ex.map(_who, list(range(6)), _count_init, ("b",))
        next(stopped)
        stopped.close()  # a map that ends early keeps no workers: the next one starts its own
        last = list(ex.map(_who, [0, 1], _count_init, ("b",)))
        assert not {r[0] for r in last} & {r[0] for r in other}
    assert _gone({r[0] for r in last})  # close() stops the kept workers


def test_workers_that_keep_dying_end_the_map_after_the_budget():
    with pytest.raises(WorkerError, match=f"died {LOCAL_RETRIES + 1} times"), Executor(RunConfig(workers=1)) as ex:
        list(ex.map(_always_die, [1, 2]))


def test_pack_takes_relative_and_absolute_folders_alike(tmp_path, monkeypatch):
    (tmp_path / "w" / "ckpt" / "ae" / "3").mkdir(parents=True)
    (tmp_path / "w" / "ckpt" / "ae" / "3" / "state.pkl").write_bytes(b"x")
    monkeypatch.chdir(tmp_path)
    want = {"ckpt/ae/3/state.pkl": b"x"}
    # a folder is absolute, or relative to root; the old bug's form (a relative workdir's own
    # path, joined to root a second time) is an error, not an empty bundle
    with pytest.raises(FileNotFoundError, match="w/w/ckpt/ae does not exist"):
        pack("w", [Path("w") / "ckpt" / "ae"])
    assert pack("w", ["ckpt/ae"]) == want
    assert pack("w", [tmp_path / "w" / "ckpt" / "ae"]) == want
    assert pack(tmp_path / "w", [Path("ckpt/ae")]) == want
    with pytest.raises(FileNotFoundError, match="does not exist"):
        pack("w", ["ckpt/gsp"])
    assert pack("w", ["ckpt/gsp"], missing_ok=True) == {}
    with pytest.raises(ValueError, match="not inside"):
        pack("w", [tmp_path])
    assert (unpack(want, tmp_path / "u") / "ckpt/ae/3/state.pkl").read_bytes() == b"x"


@pytest.mark.parametrize("address", ["h:²", "h:١٢", "h:0", "h:65536", "h:"])
def test_an_address_with_a_port_that_is_not_ascii_digits_is_a_config_error(address):
    from jpg.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match="'auto' or 'host:port'"):
        from_dict(RunConfig, {"executor": "ray", "address": address}, source="--address")


def test_bad_command_line_values_are_one_line_errors(tmp_path, capsys):
    from jpg import train

    work = tmp_path / "w"
    for argv, words in (
        (["--address", "h:²", "--executor", "ray"], "'auto' or 'host:port'"),
        (["--workers", "5000"], "workers"),
    ):
        assert train.main(["--recipe", "train/smoke.toml", "--workdir", str(work), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and words in err and "Traceback" not in err
    assert not work.exists()


_TQDM_IN_WORKERS = """
import sys
import time

import tqdm
from jpg.executor import Executor, RunConfig

def bar(x):
    tqdm.tqdm(range(1), file=open("/dev/null", "w"))  # tqdm's default lock: a multiprocessing one
    if x >= 2:
        time.sleep(30)  # still busy when a map that stops early ends
    return x

if __name__ == "__main__":
    with Executor(RunConfig(workers=2)) as ex:
        if sys.argv[1] == "all":
            print(sum(ex.map(bar, [0, 1, 0, 1])))
        else:  # the first result, then the map is closed with its workers busy: terminated
            for x in ex.map(bar, [0, 2, 3, 4], ordered=True):
                print(x)
                break
"""


@pytest.mark.parametrize("how", ["all", "stopped early"])
def test_workers_leave_no_semaphore_whether_the_map_ends_or_is_stopped(tmp_path, how):
    """A worker terminated with a semaphore of its own (tqdm's default lock) leaves it to
    Python's resource tracker, which warns of "leaked semaphore objects" at the driver's exit,
    into the user's log. Workers' bars take a thread lock, so neither the workers terminated at a
    map's end nor the busy ones of a map stopped early leave one."""
    import subprocess
    import sys

    script = tmp_path / "driver.py"
    script.write_text(_TQDM_IN_WORKERS)
    cmd = [sys.executable, str(script), "all" if how == "all" else "first"]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == ("2" if how == "all" else "0"), r.stderr
    assert "leaked semaphore" not in r.stderr, r.stderr
    assert time.monotonic() - t0 < 25  # a stopped map did not wait for its busy workers' 30 s
