"""jpg.heuristic: the height heuristic's push point."""

import numpy as np
import pytest

from jpg.heuristic import heuristic_point


def test_heuristic_pushes_the_tallest_neighbour(env):
    """A tall block 4 cm east of the target, a low one 4 cm west: push at the tall one."""
    scene = [
        {"half_extents": [0.015, 0.015, 0.01], "position": [0.0, 0.0, 0.01], "yaw": 0.0},
        {"half_extents": [0.012, 0.012, 0.03], "position": [0.04, 0.0, 0.03], "yaw": 0.0},
        {"half_extents": [0.012, 0.012, 0.01], "position": [-0.04, 0.0, 0.01], "yaw": 0.0},
    ]
    obs, info = env.reset(seed=0, options={"scene": scene, "target": 0})
    a = heuristic_point(obs, info, env.cfg, below_top_m=0.01)
    box = np.asarray(env.cfg.push.box_m)
    offset = a * box / 2
    assert 0.025 <= offset[0] <= 0.05  # on the tall block (its faces span 2.8-5.2 cm)
    assert abs(offset[1]) <= 0.013
    # its top is 6 cm; the push goes 1 cm under it, clipped by the box's +2.5 cm over the target's centre
    assert offset[2] == pytest.approx(0.025, abs=1e-6)
    assert a.dtype == np.float32 and np.all(np.abs(a) <= 1)
