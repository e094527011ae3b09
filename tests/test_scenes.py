"""jpg.scenes: the direct-grasp summary of a scene config's clutter (the measurement itself,
``measure``, runs the env: ``python -m jpg.scenes``)."""

import math

import pytest

from jpg import scenes


def _record(distance, success, height=0.02):
    return {
        "seed": 0,
        "target_distance_m": distance,
        "in_workspace": 11,
        "mean_block_height_m": height,
        "mean_block_distance_m": 0.1,
        "success": success,
    }


def test_summarise_counts_the_direct_rate_overall_and_by_the_targets_distance():
    records = [_record(0.01, True), _record(0.02, False), _record(0.05, True), _record(0.30, False, 0.04)]
    out = scenes.summarise(records)
    assert (out["scenes"], out["direct_successes"], out["direct_rate"]) == (4, 2, 0.5)
    lo, hi = out["direct_rate_ci"]
    assert 0 < lo < 0.5 < hi < 1
    assert out["mean_block_height_m"] == pytest.approx(0.025)
    bins = [(b["from_m"], b["to_m"], b["scenes"], b["rate"]) for b in out["by_distance"]]
    assert bins == [(0.0, 0.04, 2, 0.5), (0.04, 0.08, 1, 1.0), (0.08, 1.0, 1, 0.0)]


def test_an_empty_bin_has_no_rate_rather_than_zero():
    out = scenes.summarise([_record(0.01, True)])
    assert [b["scenes"] for b in out["by_distance"]] == [1, 0, 0]
    assert all(math.isnan(b["rate"]) for b in out["by_distance"][1:])
