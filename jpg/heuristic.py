"""The paper's height heuristic: where it pushes, read off the depth image.

:func:`heuristic_point` is the push point of the ``heuristic`` and ``heuristic_gsp``
methods (:mod:`jpg.eval.methods`). :func:`tray_points` lifts a depth image's pixels to the
tray, for it (and, until commit cd9d882, for the removed ``push_touches`` replay count).
"""

from __future__ import annotations

import numpy as np


def tray_points(depth: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, height)`` (H, W) in metres of every pixel of a depth image (metres from the
    camera), lifted to the tray (pinhole camera looking straight down:
    ``xy = floor_xy(pixel) * depth / eye_height``, height ``eye_height - depth``)."""
    h, w = depth.shape
    half_h = cam.view_m / 2
    half_w = half_h * w / h
    cols = (np.arange(w) + 0.5) / w * 2 * half_w - half_w
    rows = half_h - (np.arange(h) + 0.5) / h * 2 * half_h
    scale = depth / cam.eye_height_m
    return cols[None, :] * scale, rows[:, None] * scale, cam.eye_height_m - depth


def heuristic_point(obs: dict, info: dict, scene_cfg, below_top_m: float = 0.01) -> np.ndarray:
    """The height baseline's push point, in the action's [-1, 1]^3 coordinates.

    Every pixel is lifted to a tray point (pinhole camera looking straight down:
    ``xy = floor_xy(pixel) * depth / eye_height``, height ``eye_height - depth``); among
    those inside the push box around the target's centre, not on the target itself, the
    highest is chosen, and the push goes ``below_top_m`` under its top (the box's z range
    and the floor clip the rest). With nothing but floor around, the box's highest point
    is used, the target included.
    """
    box = np.asarray(scene_cfg.push.box_m, float)
    depth = np.asarray(obs["depth"], float)
    x, y, height = tray_points(depth, scene_cfg.camera)
    centre = np.asarray(info["target_position"], float)
    inside = (np.abs(x - centre[0]) <= box[0] / 2) & (np.abs(y - centre[1]) <= box[1] / 2)
    around = inside & (obs["mask"] == 0)
    pool = around if np.any(around & (height > 0.005)) else inside
    if not np.any(pool):
        return np.zeros(3, np.float32)
    idx = np.argmax(np.where(pool, height, -np.inf))
    r, c = np.unravel_index(idx, depth.shape)
    point = np.array([x[r, c], y[r, c], max(height[r, c] - below_top_m, 0.0)])
    offset = (point - centre) / (box / 2)
    return np.clip(offset, -1.0, 1.0).astype(np.float32)
