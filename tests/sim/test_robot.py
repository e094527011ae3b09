"""jpg.sim.robot: the gripper's geometry helpers (the arm itself is exercised through the
env in test_physics.py)."""

import math

import numpy as np
import pytest

from jpg.sim import robot


@pytest.mark.parametrize("yaw", np.linspace(-2 * math.pi, 2 * math.pi, 17))
def test_the_jaw_closes_along_the_asked_axis_with_a_short_turn(yaw):
    t = robot.jaw_angle_for_axis(yaw)
    assert -math.pi / 2 <= t < math.pi / 2
    closing = np.array([-math.cos(t), math.sin(t)])  # the jaw's closing direction at angle t
    axis = np.array([math.cos(yaw), math.sin(yaw)])
    assert abs(float(closing @ axis)) == pytest.approx(1.0)  # parallel, either sign
    assert robot.jaw_angle_for_axis(yaw + math.pi) == pytest.approx(t, abs=1e-9)


def test_the_wrist_sits_the_jaw_offset_away_from_the_jaws_centre():
    for t in (-1.2, 0.0, 0.7):
        wrist = robot.wrist_xy_for_jaw([0.1, -0.05], t)
        assert np.hypot(*(wrist - [0.1, -0.05])) == pytest.approx(robot.JAW_OFFSET_M)
        assert wrist + robot.JAW_OFFSET_M * np.array([math.sin(t), math.cos(t)]) == pytest.approx([0.1, -0.05])


def test_the_fingertips_reach_lowest_at_finger_angle_zero_and_either_side_alike():
    assert robot.tip_drop(0.0) == robot.TIP_DROP_M
    assert robot.tip_drop(0.3) == pytest.approx(robot.tip_drop(-0.3))
    assert robot.tip_drop(0.3) < robot.TIP_DROP_M
