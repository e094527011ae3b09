"""The overhead RGB-D camera.

It hangs ``eye_height_m`` above the floor's centre and looks straight down, with the
image's up along +y and its right along +x: pixel (row, col) covers tray points with y
falling down the rows and x rising along the columns, like a map.
"""

from __future__ import annotations

import numpy as np

from jpg.sim.config import CameraConfig


class Camera:
    def __init__(self, pb, cfg: CameraConfig):
        self.pb = pb
        self.cfg = cfg
        self.view = pb.computeViewMatrix(
            cameraEyePosition=[0.0, 0.0, cfg.eye_height_m],
            cameraTargetPosition=[0.0, 0.0, 0.0],
            cameraUpVector=[0.0, 1.0, 0.0],
        )
        self.proj = pb.computeProjectionMatrixFOV(
            fov=cfg.fov_deg, aspect=cfg.width / cfg.height, nearVal=cfg.near_m, farVal=cfg.far_m
        )

    def capture(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres from the eye along
        the optical axis, segmentation (H, W) int32 body ids (-1 for nothing)."""
        cfg = self.cfg
        _, _, rgba, zbuf, seg = self.pb.getCameraImage(
            cfg.width,
            cfg.height,
            viewMatrix=self.view,
            projectionMatrix=self.proj,
            shadow=0,
            renderer=self.pb.ER_TINY_RENDERER,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cfg.height, cfg.width, 4)[..., :3].copy()
        z = np.asarray(zbuf, dtype=np.float64).reshape(cfg.height, cfg.width)
        near, far = cfg.near_m, cfg.far_m
        depth = (far * near / (far - (far - near) * z)).astype(np.float32)
        seg = np.asarray(seg, dtype=np.int32).reshape(cfg.height, cfg.width)
        return rgb, depth, seg

    def render(self, size: int) -> np.ndarray:
        """A larger oblique colour view of the scene, arm included, for figures and videos."""
        pb = self.pb
        view = pb.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[-0.12, 0.0, 0.12], distance=1.0, yaw=60.0, pitch=-30.0, roll=0.0, upAxisIndex=2
        )
        proj = pb.computeProjectionMatrixFOV(fov=50.0, aspect=1.0, nearVal=0.05, farVal=3.0)
        _, _, rgba, _, _ = pb.getCameraImage(
            size,
            size,
            viewMatrix=view,
            projectionMatrix=proj,
            shadow=0,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3].copy()

    def pixel_of(self, xy) -> tuple[float, float]:
        """(row, col), fractional, of the floor-level tray point ``xy``: pixel ``(r, c)`` of
        :meth:`capture` shows the point at ``(r, c)``. PyBullet's tiny renderer samples
        the rows half a pixel off the centres a pinhole gives (measured: the silhouettes of
        :meth:`box_silhouette` match its masks pixel for pixel with this shift)."""
        cfg = self.cfg
        half_h = cfg.view_m / 2
        half_w = half_h * cfg.width / cfg.height
        col = (xy[0] + half_w) / (2 * half_w) * cfg.width - 0.5
        row = (half_h - xy[1]) / (2 * half_h) * cfg.height - 0.5
        return row - 0.5, col + 0.5

    def box_silhouette(self, position, orientation, half_extents) -> np.ndarray:
        """(H, W) bool: the pixels whose centres a box would cover with nothing in front of
        it, from its pose and half extents alone (no rendering, so the scene is untouched).
        The camera is a pinhole over the floor's centre: a point ``z`` above the floor shows
        where the floor point ``xy * h / (h - z)`` would (``h``: the eye's height), and a
        convex body's outline is the convex hull of its corners' images."""
        cfg = self.cfg
        h = cfg.eye_height_m
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
        corners = np.asarray(position, np.float64) + (signs * np.asarray(half_extents)) @ _rotation(orientation).T
        scale = h / np.maximum(h - corners[:, 2], 1e-6)
        rows, cols = self.pixel_of((corners[:, 0] * scale, corners[:, 1] * scale))
        hull = _convex_hull(np.stack([cols, rows], axis=1))
        rr, cc = np.mgrid[0 : cfg.height, 0 : cfg.width]
        inside = np.ones((cfg.height, cfg.width), bool)
        for a, b in zip(hull, np.roll(hull, -1, axis=0)):  # counter-clockwise: every centre left of every edge
            inside &= (b[0] - a[0]) * (rr - a[1]) - (b[1] - a[1]) * (cc - a[0]) >= 0
        return inside


def _rotation(q) -> np.ndarray:
    """The rotation matrix of the quaternion ``(x, y, z, w)``."""
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """The convex hull of 2-D points, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 9)))

    def half(seq):
        out = []
        for p in seq:
            while len(out) >= 2 and (
                (out[-1][0] - out[-2][0]) * (p[1] - out[-2][1]) - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0]) <= 0
            ):
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(reversed(pts)))
