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
        """(row, col), fractional, of the floor-level tray point ``xy``."""
        cfg = self.cfg
        half_h = cfg.view_m / 2
        half_w = half_h * cfg.width / cfg.height
        col = (xy[0] + half_w) / (2 * half_w) * cfg.width - 0.5
        row = (half_h - xy[1]) / (2 * half_h) * cfg.height - 0.5
        return row, col
