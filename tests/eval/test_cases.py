"""jpg.eval.cases: the hand-built scenes, checked in the simulator."""

import numpy as np
import pytest

from jpg.eval import cases
from tests.conftest import grasp_action


def test_variants_are_fixed_by_case_and_number():
    a, b = cases.scene("boxed_in", 3), cases.scene("boxed_in", 3)
    assert a == b and a != cases.scene("boxed_in", 4) and a["target"] == 0
    assert cases.digest("covered", 1) == cases.digest("covered", 1) != cases.digest("covered", 2)
    assert [len(cases.scene(c, 0)["scene"]) for c in cases.CASES] == [1, 3, 5, 2, 5, 4, 9, 2, 2]
    with pytest.raises(ValueError, match="unknown hard case 'boxed'; expected one of lone, sandwiched"):
        cases.scene("boxed", 0)


def test_a_direct_grasp_fails_on_every_hard_case_and_succeeds_on_the_control(env):
    """What makes them hard cases: on three variants of each, the grasp straight away fails,
    while the target alone (the control) is lifted; the covered target is mostly hidden."""
    for case in cases.CASES:
        lifted, visible = [], []
        for k in range(3):
            obs, _ = env.reset(seed=k, options=cases.scene(case, k))
            visible.append(env.target_visibility(obs["mask"]))
            _, _, terminated, _, info = env.step(grasp_action())
            assert terminated
            lifted.append(info["grasp_success"])
        if case == "lone":
            assert all(lifted) and min(visible) == 1.0
        else:
            assert not any(lifted), case
        if case == "covered":
            assert max(visible) < 0.6
        elif case == "edge_walled":  # near the frame's edge: a corner of it can fall outside
            assert min(visible) > 0.8, (case, visible)
        else:
            assert min(visible) > 0.9, (case, visible)
    assert np.isfinite(visible).all()


def test_the_edge_case_lies_by_the_workspace_edge_with_its_wall_on_the_inner_side():
    """edge_walled: the target's centre 9.5-10.5 cm out, and the wall between it and the centre."""
    for k in range(5):
        target, wall = cases.scene("edge_walled", k)["scene"]
        r_t, r_w = np.hypot(*target["position"][:2]), np.hypot(*wall["position"][:2])
        assert cases.EDGE_RADIUS_M[0] - 1e-9 <= r_t <= cases.EDGE_RADIUS_M[1] + 1e-9
        assert r_w < r_t - 0.02
