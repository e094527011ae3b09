import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import jpg


@pytest.fixture
def env():
    """A fresh PushGrasp env with the default scene (unwrapped: the tests look inside)."""
    e = gym.make(jpg.ENV_ID).unwrapped
    yield e
    e.close()


def grasp_action():
    return {"primitive": 1, "point": np.zeros(3, np.float32)}


def push_action(x, y, z):
    return {"primitive": 0, "point": np.array([x, y, z], np.float32)}


def inline(recipe):
    """``recipe`` with its stages run in this process (``executor = "inline"``), for tests
    whose results do not depend on where the work runs: no pool to spawn, and the
    compilations of earlier tests reused."""
    from dataclasses import replace

    return replace(recipe, run=replace(recipe.run, executor="inline"))


_SMOKE_FIXTURES = {"readme_smoke_run", "smoke_workdir"}
_README_RUN: dict = {}  # the README's smoke run, started when the tests are collected


def _start_readme_smoke_run(root: Path) -> None:
    """``python -m jpg.train --recipe train/smoke.toml`` in ``root``, a fresh folder holding
    copies of the recipes and scenes, in the background (its output to files)."""
    import shutil
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    shutil.copytree(repo / "train", root / "train")
    shutil.copytree(repo / "envs", root / "envs")
    built = os.environ.get("JPG_TEST_SMOKE_WORKDIR")  # development only: a smoke run made earlier by this code
    if built:
        shutil.copytree(built, root / "runs" / "smoke")
    out, err = open(root / "stdout.txt", "w"), open(root / "stderr.txt", "w")  # closed by the fixture
    proc = subprocess.Popen(
        [sys.executable, "-m", "jpg.train", "--recipe", "train/smoke.toml", "--no-progress"],
        cwd=root,
        stdout=out,
        stderr=err,
        text=True,
    )
    _README_RUN.update(root=root, proc=proc, files=(out, err))


def pytest_collection_modifyitems(session, config, items):
    """The tests that need the README's smoke run go last, and the run starts now, in the
    background: the tests before them run while it works (it spends much of its time in
    its two pool workers, and the suite in one process)."""
    needs = [i for i in items if _SMOKE_FIXTURES & set(getattr(i, "fixturenames", ()))]
    if not needs or config.option.collectonly:
        return
    items[:] = [i for i in items if i not in needs] + needs
    base = Path(config._tmp_path_factory.getbasetemp()) if hasattr(config, "_tmp_path_factory") else None
    root = (base or Path(__import__("tempfile").mkdtemp())) / "readme-smoke"
    root.mkdir(parents=True)
    _start_readme_smoke_run(root)


def pytest_sessionfinish(session, exitstatus):
    """A run that no test waited for (the session stopped early) is stopped, not left behind."""
    proc = _README_RUN.get("proc")
    if proc is not None and proc.poll() is None:
        proc.terminate()
        proc.wait(timeout=60)


@pytest.fixture(scope="session")
def readme_smoke_run(tmp_path_factory):
    """The smoke run as the README gives it, made once for the suite:
    ``python -m jpg.train --recipe train/smoke.toml`` in a fresh folder holding copies of
    the recipes and scenes, with the default (relative) workdir ``runs/smoke`` and the
    recipe's own executor (a local pool of spawned workers). ``(folder, return code,
    stdout, stderr)``; on 2c54bda this command's eval stage hung."""
    if not _README_RUN:  # not started at collection (a test asked for it some other way)
        root = tmp_path_factory.mktemp("readme-smoke")
        _start_readme_smoke_run(root)
    run = _README_RUN
    try:
        rc = run["proc"].wait(timeout=900)
    finally:
        for f in run["files"]:
            f.close()
    out, err = ((run["root"] / f).read_text() for f in ("stdout.txt", "stderr.txt"))
    if rc != 0:
        pytest.fail(f"the README's smoke command failed ({rc}):\n{err[-3000:]}")
    return run["root"], rc, out, err


@pytest.fixture(scope="session")
def smoke_workdir(readme_smoke_run):
    """A workdir with every stage of the smoke recipe done: the README's smoke run (shared by
    tests: copy it before changing it)."""
    return readme_smoke_run[0] / "runs" / "smoke"
