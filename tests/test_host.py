"""jpg.host: the env side of the SAC loop, which the jitted tick calls (the loop itself is
tested in test_rollout.py, over the same scripted env)."""

import numpy as np
import pytest

from jpg import host as host_lib
from tests.test_rollout import _ScriptedEnv


def test_host_start_and_finish_pair_up_and_pass_env_errors_on():
    seed0 = 2_000_000
    host = host_lib.PushHost(_ScriptedEnv({seed0: [0.2, 0.3], seed0 + 1: [0.5]}), seed0, 3)
    stats = host_lib.EpisodeStats(*(np.float32(0),) * 6)
    with pytest.raises(RuntimeError, match="without start"):
        host.finish(0, 0.0)
    host.start(np.int32(host_lib.START), np.zeros(3, np.float32), np.bool_(False), stats)
    with pytest.raises(RuntimeError, match="twice"):
        host.start(np.int32(host_lib.START), np.zeros(3, np.float32), np.bool_(False), stats)
    reply = host.finish(0, 0.0)
    assert reply.rgb.shape == (8, 8, 3) and host.seed == seed0
    host.start(np.int32(host_lib.PUSH), np.zeros(3, np.float32), np.bool_(False), stats)
    host.finish(0, 0.0)
    host.start(np.int32(host_lib.PUSH), np.zeros(3, np.float32), np.bool_(False), stats)  # past the script's end
    with pytest.raises(IndexError):
        host.finish(0, 0.0)
    host.start(np.int32(host_lib.START), np.zeros(3, np.float32), np.bool_(False), stats)  # usable again
    assert host.finish(0, 0.0).mask.sum() == 4
