"""experiments/ik_iterations.py and experiments/ik_knots.py: the IK diagnostics behind the env's
floors (docs/results/2026-12-24-env-profile.md) measure what they say and leave the env as it was."""

import importlib.util
from pathlib import Path

import numpy as np

from jpg.sim import robot as robot_mod

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fewer_iterations_leave_the_wrist_farther_from_its_target():
    """100 iterations reproduce the env's own solves, 10 miss the target by more; the recorded
    solves are the push's and the grasp's, and the env's solver is back afterwards."""
    ik = _load("ik_iterations")
    env, solves = ik.record(1)
    try:
        assert len(solves) > 10  # a push and a grasp each solve IK every centimetre of their moves
        n = len(solves)
        env.world.robot._ik([0.5, 0.0, 0.3])  # the recorder is gone: this solve is not recorded
        assert len(solves) == n
        full, few = ik.compare(env, solves, iterations=(100, 10))
        assert full["same_as_100"] == 1.0 and few["same_as_100"] < 1.0
        assert few["wrist_error_median_m"] > full["wrist_error_median_m"]
        assert few["ms_per_solve"] > 0 and full["ms_per_solve"] > 0  # how much cheaper: the script's to print
    finally:
        env.close()


def test_wider_knots_solve_less_and_bend_the_line_more_and_the_spacing_is_put_back():
    knots = _load("ik_knots")
    plain = robot_mod.IK_KNOT_M
    one, three = knots.run(2, (0.01, 0.03))
    assert robot_mod.IK_KNOT_M == plain == 0.01
    assert three["knot_solves_per_scene"] < one["knot_solves_per_scene"]
    assert three["line_error_median_m"] > one["line_error_median_m"] > 0
    assert one["push_ratio"] == 1.0 and np.isfinite(three["push_ratio"])
