"""The scene specification: ``envs/*.toml`` loaded into frozen dataclasses.

All lengths are metres in the tray frame: origin at the centre of the tray floor's top
surface, z up. ``envs/clutter11.toml`` is the paper's scene; every field documented
here can be set there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from jpg.config import bounds, choices, load_toml

ENVS_DIR = Path(__file__).resolve().parents[2] / "envs"
DEFAULT_SCENE = ENVS_DIR / "clutter11.toml"


@dataclass(frozen=True)
class BlocksConfig:
    """The random boxes dropped into the tray at every reset.

    Sizes are full side lengths. The narrow side must fit the open gripper's jaw
    (11.8 cm at the tips) with room to spare, so at most 6 cm. Sizes are drawn on a
    grid of ``size_step_m`` so that the simulator can reuse collision shapes: a
    continuous size would leak one shape per block per reset.
    """

    count: int = field(default=11, metadata=bounds(1, 30))
    narrow_m: tuple[float, float] = field(default=(0.022, 0.05), metadata=bounds(0.01, 0.06))
    long_m: tuple[float, float] = field(default=(0.03, 0.06), metadata=bounds(0.01, 0.12))
    height_m: tuple[float, float] = field(default=(0.02, 0.04), metadata=bounds(0.01, 0.08))
    size_step_m: float = field(default=0.0025, metadata=bounds(0.0005, 0.01))
    mass_kg: float = field(default=0.1, metadata=bounds(0.01, 1.0))
    lateral_friction: float = field(default=1.0, metadata=bounds(0.05, 2.0))
    orientation: str = field(default="full", metadata=choices("full", "yaw"))
    # The drop: one block every drop_interval_steps, its centre released at
    # drop_height_m over a random point of the square of half side drop_half_extent_m
    # around the floor's centre (higher only if the pile or a falling block is there).
    drop_height_m: float = field(default=0.10, metadata=bounds(0.0, 0.5))
    drop_interval_steps: int = field(default=12, metadata=bounds(1, 240))
    drop_half_extent_m: float = field(default=0.03, metadata=bounds(0.0, 0.15))

    def _check(self) -> str | None:
        for name in ("narrow_m", "long_m", "height_m"):
            lo, hi = getattr(self, name)
            if lo > hi:
                return f"'{name}' must be [low, high] with low <= high, got {[lo, hi]}"
        if self.long_m[1] < self.narrow_m[0]:
            return "'long_m' must reach at least the smallest 'narrow_m'"
        return None


@dataclass(frozen=True)
class CameraConfig:
    """The overhead RGB-D camera, looking straight down at the floor's centre.

    ``view_m`` is the side of the floor square in the frame; with ``width`` pixels a
    floor pixel is ``view_m / width`` metres. ``near_m``/``far_m`` are distances from
    the eye, kept tight for depth precision.
    """

    width: int = field(default=64, metadata=bounds(16, 1024))
    height: int = field(default=64, metadata=bounds(16, 1024))
    eye_height_m: float = field(default=0.60, metadata=bounds(0.2, 2.0))
    view_m: float = field(default=0.26, metadata=bounds(0.05, 1.0))
    near_m: float = field(default=0.35, metadata=bounds(0.01, 2.0))
    far_m: float = field(default=0.65, metadata=bounds(0.02, 3.0))
    render_size: int = field(default=256, metadata=bounds(64, 2048))

    def _check(self) -> str | None:
        if not self.near_m < self.eye_height_m < self.far_m:
            return "need near_m < eye_height_m < far_m so that the floor lies between near and far"
        return None

    @property
    def fov_deg(self) -> float:
        """Vertical field of view that frames ``view_m`` of floor."""
        return math.degrees(2 * math.atan(self.view_m / 2 / self.eye_height_m))

    @property
    def floor_pixel_m(self) -> float:
        """Size of one pixel on the tray floor (the largest a pixel gets in the frame)."""
        return self.view_m / self.width


@dataclass(frozen=True)
class PushConfig:
    """The push primitive.

    The action's point in [-1, 1]^3 scales to an offset in a box of ``box_m`` centred
    on the target's centre (z relative to the target's centre, clipped so the
    fingertips stay ``floor_clearance_m`` above the floor). The closed gripper comes
    down above that point, descends to it, and travels ``length_m`` horizontally.

    ``direction``:
      * ``"radial"``: away from the target's centre through the contact point, so a
        push clears whatever lies beyond the point; when the point is within
        ``radial_min_m`` of the centre (no direction defined), ``fixed_direction``.
      * ``"fixed"``: always ``fixed_direction`` (a world xy vector, normalised).
    """

    box_m: tuple[float, float, float] = field(default=(0.10, 0.10, 0.05), metadata=bounds(0.0, 0.3))
    length_m: float = field(default=0.05, metadata=bounds(0.005, 0.2))
    direction: str = field(default="radial", metadata=choices("radial", "fixed"))
    fixed_direction: tuple[float, float] = field(default=(1.0, 0.0), metadata=bounds(-1.0, 1.0))
    radial_min_m: float = field(default=0.005, metadata=bounds(0.0, 0.05))
    floor_clearance_m: float = field(default=0.004, metadata=bounds(0.0, 0.05))
    speed_mps: float = field(default=0.25, metadata=bounds(0.01, 2.0))

    def _check(self) -> str | None:
        if math.hypot(*self.fixed_direction) < 1e-6:
            return "'fixed_direction' must be a non-zero xy vector"
        return None


@dataclass(frozen=True)
class GraspConfig:
    """The top-down grasp primitive and its success test."""

    lift_m: float = field(default=0.12, metadata=bounds(0.05, 0.4))
    success_height_m: float = field(default=0.05, metadata=bounds(0.01, 0.3))
    # How far below the target's top the fingertips go, at most (capped by the floor).
    depth_m: float = field(default=0.02, metadata=bounds(0.005, 0.06))
    open_angle_rad: float = field(default=0.3, metadata=bounds(0.1, 0.4))
    finger_force_nm: float = field(default=5.0, metadata=bounds(0.5, 10.0))

    def _check(self) -> str | None:
        if self.success_height_m > self.lift_m:
            return "'success_height_m' must not exceed 'lift_m'"
        return None


@dataclass(frozen=True)
class SettleConfig:
    """When a scene counts as at rest: every block slower than the thresholds."""

    linear_mps: float = field(default=0.01, metadata=bounds(1e-5, 1.0))
    angular_radps: float = field(default=0.1, metadata=bounds(1e-5, 10.0))
    min_steps: int = field(default=20, metadata=bounds(0, 1000))
    max_steps: int = field(default=300, metadata=bounds(1, 5000))
    check_every: int = field(default=5, metadata=bounds(1, 100))


@dataclass(frozen=True)
class SceneConfig:
    """A whole scene: tray, blocks, camera, primitives and episode limits."""

    name: str = "clutter11"
    tray_half_extent_m: float = field(default=0.2, metadata=bounds(0.1, 0.4))
    tray_wall_height_m: float = field(default=0.06, metadata=bounds(0.0, 0.3))
    # The workspace is the square the camera sees; a target whose centre leaves the
    # square of this half side ends the episode.
    workspace_half_extent_m: float = field(default=0.13, metadata=bounds(0.02, 0.4))
    max_pushes: int = field(default=5, metadata=bounds(0, 50))
    timestep_s: float = field(default=1.0 / 240.0, metadata=bounds(1e-4, 0.02))
    blocks: BlocksConfig = field(default_factory=BlocksConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    push: PushConfig = field(default_factory=PushConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    settle: SettleConfig = field(default_factory=SettleConfig)

    def _check(self) -> str | None:
        if self.workspace_half_extent_m > self.tray_half_extent_m:
            return "'workspace_half_extent_m' must not exceed 'tray_half_extent_m'"
        return None


def resolve_scene(path: str | Path | None) -> Path:
    """A scene path as given, or else relative to the project's root (where ``envs/`` is)."""
    if path is None:
        return DEFAULT_SCENE
    path = Path(path)
    if path.is_file() or path.is_absolute():
        return path.resolve()
    candidate = ENVS_DIR.parent / path
    return candidate.resolve() if candidate.is_file() else path


def load_scene(path: str | Path | None = None) -> SceneConfig:
    """Load and validate a scene TOML (default: ``envs/clutter11.toml``)."""
    return load_toml(SceneConfig, resolve_scene(path))
