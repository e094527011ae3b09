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
    """A workdir with the smoke recipe's collect, ae and gsp stages done (shared by tests)."""
    from jpg.train import load_recipe, run

    workdir = tmp_path_factory.mktemp("smoke")
    run(load_recipe("train/smoke.toml"), workdir, progress=False)
    return workdir
