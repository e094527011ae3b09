"""The Ray executor: the same shards and episodes as the local pool, a killed worker loses
nothing, and an address nobody answers at fails in seconds."""

import json
import shutil
import threading
import time

import pytest

ray = pytest.importorskip("ray")  # in the test extra; CI runs these

from jpg import data  # noqa: E402
from jpg.config import ConfigError, from_dict  # noqa: E402
from jpg.data import CollectConfig  # noqa: E402
from jpg.eval import episodes  # noqa: E402
from jpg.executor import Executor, RunConfig  # noqa: E402
from jpg.recipe import load_recipe  # noqa: E402

pytestmark = pytest.mark.slow  # CI runs them all; -m "not slow" skips them

CFG = CollectConfig(num_attempts=24, shard_size=3, push_share=0.5, max_pushes=2)


@pytest.fixture(scope="module")
def ray_executor():
    with Executor(RunConfig(executor="ray", workers=2)) as ex:
        ex.ray()
        yield ex


@pytest.fixture(scope="module")
def local_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    data.collect(CFG, d, progress=False)
    return data.read_manifest(d)


def _shards(manifest):
    return [(e["file"], e["count"], e["sha256"]) for e in manifest["shards"]]


def test_ray_and_local_give_byte_identical_shards(ray_executor, local_data, tmp_path):
    data.collect(CFG, tmp_path, progress=False, executor=ray_executor)
    got = data.read_manifest(tmp_path)
    assert _shards(got) == _shards(local_data)
    assert got["counts"] == local_data["counts"]


def _ray_task_workers():
    import psutil

    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if cmd.startswith("ray::_run_item"):
            out.append(p)
    return out


def test_a_killed_worker_loses_no_shard(ray_executor, local_data, tmp_path):
    """Kill a Ray worker in the middle of a collection: its task runs again elsewhere, the
    stage completes, and the manifest equals a clean run's."""
    killed = []

    def killer():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            m = tmp_path / "manifest.json"
            if m.is_file() and json.loads(m.read_text())["shards"]:
                for p in _ray_task_workers():
                    p.kill()
                    killed.append(p.pid)
                    break
            time.sleep(0.01)

    t = threading.Thread(target=killer)
    t.start()
    data.collect(CFG, tmp_path, progress=False, executor=ray_executor)
    t.join()
    assert killed, "no Ray worker was running a task to kill"
    assert _shards(data.read_manifest(tmp_path)) == _shards(local_data)


def test_ray_and_local_give_identical_episodes(ray_executor, smoke_workdir, tmp_path, open_look):
    recipe = load_recipe("train/smoke.toml")
    work = tmp_path / "w"
    shutil.copytree(smoke_workdir, work, ignore=shutil.ignore_patterns("data", "episodes.jsonl"))
    local = [json.loads(x) for x in (smoke_workdir / "eval" / "episodes.jsonl").read_text().splitlines()]
    # every method on the test scenes and on one hand-built case: what Ray's workers must reproduce
    local = [
        e
        for e in local
        if "retry_actions" not in e
        and (e["seed"] in recipe.test_seeds() and "case" not in e or e.get("case") == "sandwiched")
    ]
    assert any(e.get("case") == "sandwiched" for e in local)  # a case the smoke recipe plays
    assert {e["method"] for e in local} == set(recipe.eval.methods)
    runs = {r.name: r for m in recipe.eval.methods for r in episodes.runs_of(recipe, m)}
    jobs = [episodes.Job(runs[e["method"]], e["seed"], e["tau"], e["max_pushes"], e.get("case")) for e in local]
    with open_look(work):
        got = episodes.run_jobs(work, recipe, jobs, progress=False, executor=ray_executor)
    assert list(got.values()) == local


def test_an_unreachable_address_fails_in_seconds_naming_it(tmp_path, capsys):
    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match="127.0.0.1:9"):
        Executor(RunConfig(executor="ray", address="127.0.0.1:9")).ray()
    assert time.perf_counter() - t0 < 10
    # from the command line: a clear error, exit code 2, nothing written
    from jpg import train

    work = tmp_path / "w"
    argv = ["--recipe", "train/smoke.toml", "--workdir", str(work), "--executor", "ray", "--address", "127.0.0.1:9"]
    assert train.main(argv) == 2
    assert "127.0.0.1:9" in capsys.readouterr().err and not work.exists()


@pytest.mark.parametrize(
    "section, words",
    [
        ({"executor": "local", "address": "auto"}, "'address' is for executor = 'ray'"),
        ({"executor": "ray", "address": "somewhere"}, "'auto' or 'host:port'"),
        ({"executor": "slurm"}, "executor"),
    ],
)
def test_bad_run_section(section, words):
    with pytest.raises(ConfigError, match=words):
        from_dict(RunConfig, section, source="r.toml")


def test_a_worker_that_cannot_start_ends_the_map_with_its_error(ray_executor):
    """The eval workers' initializer on an empty model bundle (what a relative workdir packed
    on 2c54bda): the map stops at once with the worker's error, as on the local pool."""
    from jpg.executor import WorkerError

    recipe = load_recipe("train/smoke.toml")
    t0 = time.perf_counter()
    with pytest.raises(WorkerError, match="could not start: FileNotFoundError: no ae checkpoint"):
        job = episodes.Job(episodes.Run("direct", "direct"), 4000000, 0.9, 2)
        list(ray_executor.map(episodes._job, [job] * 4, episodes._init_worker, ({}, recipe)))
    assert time.perf_counter() - t0 < 60


def test_workers_that_keep_dying_end_the_map_after_the_budget(ray_executor):
    import os

    from jpg.executor import RAY_TASK_RETRIES, WorkerError

    with pytest.raises(WorkerError, match=f"budget of {RAY_TASK_RETRIES} retries"):
        list(ray_executor.map(os._exit, [3]))  # each try kills the worker process that runs it
