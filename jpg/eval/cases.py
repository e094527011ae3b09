"""Hand-built hard cases: scripted scenes where a direct grasp fails, and one control.

Each case is a small layout in the target's own frame (``u`` along its narrow side, the
axis the jaw closes on; ``v`` along its long side), turned by a random yaw and moved to a
random point near the tray's centre; sizes and gaps are jittered too. Variant ``k`` of a
case is drawn from ``numpy.random.default_rng([case index, k])``, so a case's variants are
the same on every machine. The target is always block 0, and the env places the blocks
exactly (``reset(options=scene(case, k))``).

* ``lone``: the target alone; the control: a direct grasp should succeed.
* ``sandwiched``: two taller blocks pressed against both sides of the target's narrow
  axis: the open jaw cannot get down beside it.
* ``boxed_in``: sandwiched, and two more blocks against its ends: walls on all four sides.
* ``covered``: a flat block lying across the target's top.
* ``dense_row``: a row of five blocks side by side along the narrow axis, the target in
  the middle.
* ``walled_three``: walls on both narrow sides and one end (a U open at the other end).
* ``grid``: a tight 3 x 3 grid of blocks of the target's size, the target in the middle.
* ``against_wall``: one taller block flush against one narrow side; the other side is free.
* ``edge_walled``: near the edge of the workspace (its centre 9.5-10.5 cm from the camera's
  axis, its narrow side facing outward), with a taller block flush against its inner side:
  the push that frees it can send it out of the workspace.

The categories follow the hard-case sets of VPG (Zeng et al. 2018), Xu et al. 2021 and VFT
(Huang et al. 2022): a target walled on several sides, tight rows and grids, a target by
the workspace's edge, and stacks.

``tests/eval/test_cases.py`` checks that a direct grasp fails on most variants of each hard
case and succeeds on the control.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math

import numpy as np

CASES = (
    "lone",
    "sandwiched",
    "boxed_in",
    "covered",
    "dense_row",
    "walled_three",
    "grid",
    "against_wall",
    "edge_walled",
)
EDGE_RADIUS_M = (0.095, 0.105)  # edge_walled: the target's distance from the camera's axis


def _target(rng) -> tuple[float, float, float]:
    """Half extents (narrow, long, height) of a target the open jaw can take."""
    return float(rng.uniform(0.012, 0.02)), float(rng.uniform(0.022, 0.028)), float(rng.uniform(0.012, 0.016))


def _layout(case: str, rng) -> list[tuple[tuple, tuple]]:
    """``[(half extents, (u, v, z))]`` in the target's frame, the target first."""
    n, ln, h = _target(rng)
    out = [((n, ln, h), (0.0, 0.0, h))]

    def gap():
        return float(rng.uniform(0.0005, 0.002))

    if case == "lone":
        return out
    if case in ("sandwiched", "boxed_in", "walled_three", "against_wall", "edge_walled"):
        wall = (0.015, float(rng.uniform(0.035, 0.045)), h + float(rng.uniform(0.004, 0.008)))
        sides = (-1, 1) if case in ("sandwiched", "boxed_in", "walled_three") else (-1,)  # -1: the inner side
        for side in sides:
            out.append((wall, (side * (n + wall[0] + gap()), 0.0, wall[2])))
        ends = {"boxed_in": (-1, 1), "walled_three": (1,)}.get(case, ())
        for side in ends:
            end = (n + 2 * wall[0], 0.012, wall[2])
            out.append((end, (0.0, side * (ln + end[1] + gap()), end[2])))
        return out
    if case == "grid":
        for i in (-1, 0, 1):
            for j in (-1, 0, 1):
                if i or j:
                    du, dv = 2 * n + float(rng.uniform(0.001, 0.003)), 2 * ln + float(rng.uniform(0.001, 0.003))
                    out.append(((n, ln, h), (i * du, j * dv, h)))
        return out
    if case == "covered":
        cover = (float(rng.uniform(0.028, 0.035)), float(rng.uniform(0.015, 0.02)), 0.01)
        out.append((cover, (float(rng.uniform(-0.003, 0.003)), 0.0, 2 * h + cover[2] + 0.0005)))
        return out
    if case == "dense_row":
        u = n
        for side in (-1, 1):
            u = n
            for _ in range(2):
                nb, lb, hb = _target(rng)
                u += gap() + nb
                out.append(((nb, lb, max(hb, h)), (side * u, 0.0, max(hb, h))))
                u += nb
        return out
    raise ValueError(f"unknown hard case {case!r}; expected one of {', '.join(CASES)}")


def scene(case: str, variant: int) -> dict:
    """The reset options of variant ``variant`` of ``case``: ``{"scene": [...], "target": 0}``."""
    if case not in CASES:
        raise ValueError(f"unknown hard case {case!r}; expected one of {', '.join(CASES)}")
    rng = np.random.default_rng([CASES.index(case), int(variant)])
    yaw = float(rng.uniform(-math.pi, math.pi))
    centre = rng.uniform(-0.02, 0.02, 2)
    if case == "edge_walled":  # out along the target's narrow axis (u), the wall on the inner side
        centre = float(rng.uniform(*EDGE_RADIUS_M)) * np.array([math.cos(yaw), math.sin(yaw)])
    c, s = math.cos(yaw), math.sin(yaw)
    blocks = []
    for half, (u, v, z) in _layout(case, rng):
        x, y = centre[0] + c * u - s * v, centre[1] + s * u + c * v
        blocks.append({"half_extents": [round(q, 6) for q in half], "position": [float(x), float(y), z], "yaw": yaw})
    return {"scene": blocks, "target": 0}


@functools.lru_cache(maxsize=4096)
def digest(case: str, variant: int) -> str:
    """A short hash of the variant's layout: a cached episode is reused only on the same one."""
    return hashlib.sha256(json.dumps(scene(case, variant), sort_keys=True).encode()).hexdigest()[:16]
