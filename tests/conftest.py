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


@pytest.fixture(scope="session")
def smoke_workdir(tmp_path_factory):
    """A workdir with every stage of the smoke recipe done (shared by tests: copy it before
    changing it). Its stages run in this process (``executor = "inline"``: no result depends
    on it), so the suite compiles each jitted function once and spawns no pool."""
    from dataclasses import replace

    from jpg.train import load_recipe, run

    workdir = tmp_path_factory.mktemp("smoke")
    recipe = load_recipe("train/smoke.toml")
    run(replace(recipe, run=replace(recipe.run, executor="inline")), workdir, progress=False)
    return workdir
