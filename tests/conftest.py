import contextlib
import os
import sys
import tempfile
from pathlib import Path

# One compilation cache for the whole session, set before JAX starts: pytest-xdist's workers
# and every process the tests start (pools, the smoke run, the notebook's kernel) inherit it, so
# a computation compiled once (the same program, shapes and flags) is read back, not compiled
# again; much of the suite's time is XLA compiling the same small programs. Entries are exact
# executables, so results do not change. Its own folder, made by the first process (the one
# that owns it removes it at the end). No size limit: with one, JAX locks the folder and lists it
# at every write, which cost more system time than the cache saved; an entry read while another
# process writes it fails to decompress, and JAX then compiles (with a warning).
# Only under pytest: a script that imports this module for its helpers gets no folder that
# nothing would remove.
_MADE_JAX_CACHE = "pytest" in sys.modules and "JPG_TEST_JAX_CACHE" not in os.environ
if _MADE_JAX_CACHE:
    os.environ["JPG_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="jpg-test-jax-cache-")
if "JPG_TEST_JAX_CACHE" in os.environ:
    os.environ.update(
        JAX_COMPILATION_CACHE_DIR=os.environ["JPG_TEST_JAX_CACHE"],
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )

# XLA:CPU's machine code unoptimised (LLVM at -O0) for the whole session, every process it
# starts included: most of the suite's time is compiling small programs that then run a few
# times, and -O0 compiles them in far less (docs/results/2026-12-24-suite-time-o0.md has the
# suite's time both ways). The programs are the same HLO; their floats can differ in the last
# bits from an optimised build's, so the tests compare numbers computed within the session, as
# they always have, and a figure of a run made outside it only to a tolerance.
# JPG_TEST_XLA_OPTIMISE=1 keeps XLA's default (the flag in XLA_FLAGS already: left as it is).
if "pytest" in sys.modules and os.environ.get("JPG_TEST_XLA_OPTIMISE") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in _flags:
        os.environ["XLA_FLAGS"] = f"{_flags} --xla_backend_optimization_level=0".strip()

# Every look at test scenes is a line of the test ledger (jpg.eval.ledger): under pytest, a
# ledger of the session's own (each test gets a fresh one, below), never the project's.
if "pytest" in sys.modules:
    os.environ["JPG_TEST_LEDGER"] = os.path.join(tempfile.mkdtemp(prefix="jpg-test-ledger-"), "ledger.jsonl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jpg  # noqa: E402


@pytest.fixture(autouse=True)
def _own_test_ledger(tmp_path, monkeypatch):
    """Each test's looks at test scenes go to a ledger of its own (processes it starts inherit it)."""
    monkeypatch.setenv("JPG_TEST_LEDGER", str(tmp_path / "test_ledger.jsonl"))


@contextlib.contextmanager
def _open_test_look(work):
    from jpg.eval import ledger

    models = {"run": "tests", "ae": None, "gsp": None, "policies": {}}
    with ledger.test_look(work, models, "train/tests.toml", [3000000, 3999999], "regression check") as look:
        yield look
        look["results"] = {"models": models, "commit": None, "seeds": [3000000], "tau": {"rule": "fixed", "value": 0}}


@pytest.fixture
def open_look():
    """``with open_look(work):``: a look at run ``work``'s test scenes, for a test that reads
    them through jpg.eval.episodes.run_jobs (a regression check in the test's own ledger)."""
    return _open_test_look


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


def tiny_predictor(seed: int = 0, **kw):
    """An untrained predictor with a small autoencoder (latent 8, two conv layers) and GSP:
    for tests of the code around the predictor, where its size changes nothing but the time
    (the default autoencoder's jitted chunk takes some ten seconds to compile)."""
    from jpg.autoencoder import AEConfig
    from jpg.gsp import GSPConfig
    from jpg.predictor import random_predictor

    ae_cfg, gsp_cfg = AEConfig(latent_dim=8, channels=(8, 16)), GSPConfig(hidden=(16,))
    return random_predictor(seed, ae_cfg=ae_cfg, gsp_cfg=gsp_cfg, **kw)


def inline(recipe):
    """``recipe`` with its stages run in this process (``executor = "inline"``), for tests
    whose results do not depend on where the work runs: no pool to spawn, and the
    compilations of earlier tests reused."""
    from dataclasses import replace

    return replace(recipe, run=replace(recipe.run, executor="inline"))


_SMOKE_FIXTURES = {"readme_smoke_run", "smoke_workdir"}
_LAUNCHED: list = []
_ONE_GROUP_PER_TEST = {"tests/test_bench.py"}
# the files whose smoke-run tests take longest (30-40 s each under xdist, 2026-12-21), longest first
_LONG_SMOKE_GROUPS = (
    "tests/test_train.py",
    "tests/test_notebooks.py",
    "tests/test_ablation.py",
    "tests/test_ray.py",
    "tests/eval/test_cli.py",
)
_SMOKE_DIR = "readme-smoke"  # in the session's shared base folder (pytest-xdist's workers' parent)

# The README's command, run by a small launcher that writes its return code when it ends: under
# pytest-xdist the worker that did not start it waits for that file, not for a process handle.
_LAUNCHER = """
import subprocess, sys
from pathlib import Path
root = Path(sys.argv[1])
with open(root / "stdout.txt", "w") as out, open(root / "stderr.txt", "w") as err:
    rc = subprocess.call(sys.argv[2:], cwd=root, stdout=out, stderr=err)
(root / "rc.tmp").write_text(str(rc))
(root / "rc.tmp").rename(root / "rc.txt")
"""


def _shared_base(config) -> Path:
    """The folder every process of this session can see: pytest's base temporary folder, or,
    in a pytest-xdist worker, its parent (the controller's), which holds each worker's own."""
    base = Path(config._tmp_path_factory.getbasetemp())
    return base.parent if hasattr(config, "workerinput") else base


def _start_readme_smoke_run(base: Path) -> None:
    """``python -m jpg.train --recipe train/smoke.toml`` in ``base/readme-smoke``, a fresh
    folder holding copies of the recipes and scenes, in the background (its output to files),
    unless another process of this session started it already (the folder exists)."""
    import shutil
    import subprocess

    root = base / _SMOKE_DIR
    try:
        root.mkdir(parents=True)  # atomic: one process of the session wins
    except FileExistsError:
        return
    repo = Path(__file__).resolve().parents[1]
    shutil.copytree(repo / "train", root / "train")
    shutil.copytree(repo / "envs", root / "envs")
    built = os.environ.get("JPG_TEST_SMOKE_WORKDIR")  # development only: a smoke run made earlier by this code
    if built:
        shutil.copytree(built, root / "runs" / "smoke")
    command = [sys.executable, "-m", "jpg.train", "--recipe", "train/smoke.toml", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-c", _LAUNCHER, str(root), *command], start_new_session=True)
    _LAUNCHED.append(proc)  # kept: reaped by this process, not collected while it runs
    (root / "pid.txt").write_text(str(proc.pid))


def pytest_collection_modifyitems(session, config, items):
    """The tests that need the README's smoke run go last, and the run starts now, in the
    background: the tests before them run while it works. Under pytest-xdist (``-n``, with
    ``--dist loadgroup``) each test file is one group, run by one worker (its compiled code
    shared), and the tests of a file that need the smoke run a group of their own, at the end."""
    needs = {i for i in items if _SMOKE_FIXTURES & set(getattr(i, "fixturenames", ()))}
    if hasattr(config, "workerinput"):
        for item in items:
            path = item.nodeid.split("::")[0]
            # the benchmarks' tests share no compiled code: each is a group, to balance the workers
            group = item.nodeid if path in _ONE_GROUP_PER_TEST else path + ("::smoke" if item in needs else "")
            item.add_marker(pytest.mark.xdist_group(group))
    if not needs or config.option.collectonly:
        return
    # the smoke run's longest groups first, so that the last group a worker takes is a short one
    first = {path: rank for rank, path in enumerate(_LONG_SMOKE_GROUPS)}
    later = sorted((i for i in items if i in needs), key=lambda i: first.get(i.nodeid.split("::")[0], len(first)))
    items[:] = [i for i in items if i not in needs] + later
    _start_readme_smoke_run(_shared_base(config))


def pytest_sessionfinish(session, exitstatus):
    """A run that no test waited for (the session stopped early) is stopped, not left behind:
    by the one process that outlives the others (pytest-xdist's controller, or the only one)."""
    import signal

    config = session.config
    if hasattr(config, "workerinput"):
        return
    if _MADE_JAX_CACHE:
        import shutil

        shutil.rmtree(os.environ["JPG_TEST_JAX_CACHE"], ignore_errors=True)
    root = _shared_base(config) / _SMOKE_DIR
    if (root / "pid.txt").is_file() and not (root / "rc.txt").is_file():
        try:
            os.killpg(int((root / "pid.txt").read_text()), signal.SIGTERM)
        except ProcessLookupError:
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture(scope="session")
def readme_smoke_run(request):
    """The smoke run as the README gives it, made once for the session (for all of
    pytest-xdist's workers): ``python -m jpg.train --recipe train/smoke.toml`` in a fresh
    folder holding copies of the recipes and scenes, with the default (relative) workdir
    ``runs/smoke`` and the recipe's own executor (a local pool of spawned workers).
    ``(folder, return code, stdout, stderr)``; on 2c54bda this command's eval stage hung."""
    import time

    base = _shared_base(request.config)
    root = base / _SMOKE_DIR
    if not root.exists():  # not started at collection (a test asked for it some other way)
        _start_readme_smoke_run(base)
    deadline = time.monotonic() + 900
    while not (root / "rc.txt").is_file():
        pid = (root / "pid.txt").read_text() if (root / "pid.txt").is_file() else ""
        if pid and not _alive(int(pid)) and not (root / "rc.txt").is_file():
            pytest.fail("the README's smoke command's launcher ended without a return code")
        if time.monotonic() > deadline:
            pytest.fail("the README's smoke command did not finish in 900 s")
        time.sleep(0.5)
    rc = int((root / "rc.txt").read_text())
    out, err = ((root / f).read_text() for f in ("stdout.txt", "stderr.txt"))
    if rc != 0:
        pytest.fail(f"the README's smoke command failed ({rc}):\n{err[-3000:]}")
    return root, rc, out, err


@pytest.fixture(scope="session")
def smoke_workdir(readme_smoke_run):
    """A workdir with every stage of the smoke recipe done: the README's smoke run (shared by
    tests: copy it before changing it)."""
    return readme_smoke_run[0] / "runs" / "smoke"
