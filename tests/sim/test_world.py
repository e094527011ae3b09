"""jpg.sim.world: the push's direction (the world's physics is tested through the env in
test_physics.py and test_env.py)."""

import numpy as np
import pytest

from jpg.sim.config import PushConfig
from jpg.sim.world import push_direction


def test_a_radial_push_travels_away_from_the_centre_through_the_contact():
    d = push_direction([0.1, 0.1], [0.13, 0.14], PushConfig())
    assert d == pytest.approx([0.6, 0.8])


def test_at_the_centre_a_radial_push_falls_back_to_the_fixed_direction():
    cfg = PushConfig(fixed_direction=(0.0, -2.0), radial_min_m=0.01)
    assert push_direction([0.0, 0.0], [0.005, 0.0], cfg) == pytest.approx([0.0, -1.0])
    assert push_direction([0.0, 0.0], [0.02, 0.0], cfg) == pytest.approx([1.0, 0.0])


def test_a_fixed_push_ignores_the_contact_point():
    cfg = PushConfig(direction="fixed", fixed_direction=(3.0, 4.0))
    for contact in ([0.2, 0.0], [-0.1, 0.3]):
        d = push_direction([0.0, 0.0], contact, cfg)
        assert d == pytest.approx([0.6, 0.8]) and np.linalg.norm(d) == pytest.approx(1.0)
