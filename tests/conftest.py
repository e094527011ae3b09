import os

# The tests compile with LLVM's optimisation off: XLA's CPU compiles take a third less time
# and the suite's small models run about as fast; every comparison a test makes is between
# runs under the same flags (spawned workers inherit them). Benchmarks run without them.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jpg  # noqa: E402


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


@pytest.fixture(scope="session")
def smoke_workdir(tmp_path_factory):
    """A workdir with every stage of the smoke recipe done (shared by tests: copy it before
    changing it). Its stages run in this process (``executor = "inline"``: no result depends
    on it), so the suite compiles each jitted function once and spawns no pool."""
    import os
    import shutil

    from jpg.train import load_recipe, run

    workdir = tmp_path_factory.mktemp("smoke")
    built = os.environ.get("JPG_TEST_SMOKE_WORKDIR")  # development only: a smoke run made earlier by this code
    if built:
        shutil.copytree(built, workdir, dirs_exist_ok=True)
    run(inline(load_recipe("train/smoke.toml")), workdir, progress=False)
    return workdir
