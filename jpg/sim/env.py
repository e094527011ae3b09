"""``jpg/PushGrasp-v0``: the paper's push-then-grasp task as a gymnasium env.

Action ``{"primitive": 0 | 1, "point": float32 (3,) in [-1, 1]}``:

* primitive 0, **push**: ``point`` scales to an offset in the push box (10 x 10 x 5 cm
  by default) centred on the target's centre; the closed gripper comes down there and
  travels 5 cm horizontally (direction rule: ``PushConfig.direction``).
* primitive 1, **grasp**: top-down at the target, across its narrow side; ``point`` is
  ignored. The episode terminates after a grasp, whatever its outcome (with the reset
  option ``retry_grasps``, only after one that lifts the target: a missed grasp leaves
  the scene as the gripper left it, and pushes and grasps go on).

Observation ``{"rgb": uint8 (H, W, 3), "depth": float32 (H, W) metres from the camera,
"mask": uint8 (H, W) 0/1}``: the mask marks the target's *visible* pixels.

Reward: 1.0 for a successful grasp, else 0.0. The paper's shaped reward (Eq. 2) needs
the grasp-success predictor and lives in the training code, not here.

The episode terminates after a grasp or when the target's centre leaves the workspace;
it is truncated on step ``max_pushes + 1`` if that step is a push: the push is not
carried out (``info["push_refused"]``), so an episode never has more than ``max_pushes``.

``reset(options=...)``: ``options["scene"]``, a list of
``{"half_extents": [x, y, z], "position": [x, y, z], "yaw": rad}`` (optional ``"rgba"``),
places blocks exactly, in the tray frame; one at z = its half height rests on the floor,
one higher is dropped and settles. ``options["target"]`` picks the target's index.
``options["retry_grasps"] = True``: a missed grasp does not end the episode (the retry
protocol of Xu et al. 2021 and VFT, :mod:`jpg.eval.episodes`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from jpg.sim.config import DEFAULT_SCENE, SceneConfig, load_scene
from jpg.sim.world import BlockSpec, World

PUSH, GRASP = 0, 1
SCENE_BLOCK_KEYS = {"half_extents", "position", "yaw", "rgba"}
OPTION_KEYS = {"scene", "target", "retry_grasps"}
MAX_REDROPS = 20
DEFAULT_RGBA = (0.8, 0.3, 0.2, 1.0)


class PushGraspEnv(gym.Env):
    """The KUKA over a tray of random blocks: push to clear the target, then grasp it.

    Args:
        scene: a scene TOML path, a :class:`SceneConfig`, or None for ``envs/clutter11.toml``.
        render_mode: None or ``"rgb_array"`` (an oblique colour view of
            ``camera.render_size`` pixels, arm included).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scene: str | Path | SceneConfig | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if isinstance(scene, SceneConfig):
            cfg = scene
        elif scene is None and not DEFAULT_SCENE.is_file():
            cfg = SceneConfig()  # the dataclass defaults are clutter11's values (tested)
        else:
            cfg = load_scene(scene)
        self.cfg = cfg
        self.render_mode = render_mode
        cam = cfg.camera
        self.observation_space = spaces.Dict(
            {
                "rgb": spaces.Box(0, 255, (cam.height, cam.width, 3), np.uint8),
                "depth": spaces.Box(0.0, cam.far_m, (cam.height, cam.width), np.float32),
                "mask": spaces.Box(0, 1, (cam.height, cam.width), np.uint8),
            }
        )
        self.action_space = spaces.Dict(
            {"primitive": spaces.Discrete(2), "point": spaces.Box(-1.0, 1.0, (3,), np.float32)}
        )
        self._world: World | None = None
        self._target: int | None = None
        self._done = True
        self._needs_reset = True
        self._retry_grasps = False
        self._num_pushes = 0
        self._steps = 0

    @property
    def world(self) -> World:
        if self._world is None:
            self._world = World(self.cfg)
        return self._world

    def rebuild(self) -> None:
        """Start the simulator afresh (the tray and the arm built again), as a new env would.

        ``reset`` removes the last scene's blocks but keeps the tray and the arm, and with
        them what the physics engine remembers of earlier scenes (after a grasp, at least).
        That is invisible in most scenes and changes the last bits of a few (one validation
        episode in 120, after its fourth push), and contact physics makes the rest. Call
        this before ``reset`` where a scene's outcome must not depend on which scenes this
        env ran before: every evaluation episode and every collection shard do (26 ms
        here, against about 40 for a reset).
        """
        self.world.rebuild()
        self._needs_reset = True

    # ---------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        super().reset(seed=seed)
        scene, target_index = _parse_options(options, self.cfg)
        self._retry_grasps = bool(options.get("retry_grasps", False)) if options is not None else False
        self._needs_reset = True
        world = self.world
        if scene is not None:
            world.clear_blocks()
            world.place(scene)
            if target_index is None:
                candidates = [u for u in world.blocks if world.in_workspace(u)]
                if not candidates:
                    raise ValueError("options['scene']: no block rests inside the workspace to be the target")
                self._target = candidates[int(self.np_random.integers(len(candidates)))]
            else:
                if target_index >= len(world.blocks):
                    raise ValueError(
                        f"options['target'] must index the {len(world.blocks)} scene blocks, got {target_index}"
                    )
                self._target = world.blocks[target_index]
        else:
            for _ in range(MAX_REDROPS):
                world.clear_blocks()
                world.drop(world.random_blocks(self.np_random))
                candidates = [u for u in world.blocks if world.in_workspace(u)]
                if candidates:
                    break
            else:
                raise RuntimeError(f"no block landed in the workspace in {MAX_REDROPS} drops; check the scene config")
            self._target = candidates[int(self.np_random.integers(len(candidates)))]
        self._num_pushes = 0
        self._steps = 0
        self._done = False
        self._needs_reset = False
        self._last_grasp = None
        return self._observe(), self._info()

    # ----------------------------------------------------------------- step
    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("step() called before reset(); call env.reset() first")
        if self._done:
            raise RuntimeError("step() called after the episode ended (terminated or truncated); call env.reset()")
        primitive, point = _parse_action(action)
        world = self.world
        self._steps += 1
        reward, terminated, truncated = 0.0, False, False
        extra: dict[str, Any] = {}
        if primitive == PUSH:
            if self._num_pushes >= self.cfg.max_pushes:
                truncated = True
                extra["push_refused"] = True
            else:
                offset = point.astype(np.float64) * np.asarray(self.cfg.push.box_m) / 2
                result = world.push(self._target, offset)
                self._num_pushes += 1
                extra.update(
                    push_start=result.start.copy(),
                    push_end=result.end.copy(),
                    push_reached_depth=result.reached_depth,
                )
                if not world.in_workspace(self._target):
                    terminated = True
        else:
            target = self._target
            self._last_grasp = world.grasp(target)
            extra.update(grasp_success=self._last_grasp.success, grasp_lift_m=self._last_grasp.lift_m)
            if self._last_grasp.success:
                self._target = None
            reward = float(self._last_grasp.success)
            terminated = self._last_grasp.success or not self._retry_grasps
        self._done = terminated or truncated
        return self._observe(), reward, terminated, truncated, {**self._info(), **extra}

    # ------------------------------------------------------------- outputs
    def _observe(self) -> dict[str, np.ndarray]:
        rgb, depth, seg = self.world.capture()
        if self._target is None:
            mask = np.zeros(seg.shape, np.uint8)
        else:
            mask = (seg == self._target).astype(np.uint8)
        return {"rgb": rgb, "depth": depth, "mask": mask}

    def _info(self) -> dict[str, Any]:
        world = self.world
        info: dict[str, Any] = {"num_pushes": self._num_pushes, "num_blocks": len(world.blocks)}
        if self._target is not None:
            pos, quat = world.pose(self._target)
            info["target_position"] = pos
            info["target_orientation"] = quat
            info["target_in_workspace"] = world.in_workspace(self._target)
            info["target_index"] = world.blocks.index(self._target)
        else:  # grasped and removed
            info["target_position"] = None
            info["target_in_workspace"] = False
        if self._last_grasp is not None:
            info["grasp_success"] = self._last_grasp.success
        return info

    def target_visibility(self, mask: np.ndarray) -> float:
        """The share of the target that the camera sees: the visible pixels of ``mask`` (the
        observation's) over those the target would cover with nothing in front of it
        (:meth:`Camera.box_silhouette`, from its pose and size: the scene is not touched),
        at most 1. NaN once the target is gone."""
        if self._target is None:
            return math.nan
        world = self.world
        dims = world.pb.getCollisionShapeData(self._target, -1)[0][3]  # a box's full extents
        pos, quat = world.pose(self._target)
        whole = int(world.camera.box_silhouette(pos, quat, np.asarray(dims) / 2).sum())
        seen = int(np.count_nonzero(mask))
        return 1.0 if whole == 0 else min(1.0, seen / whole)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.world.render()
        return None

    def close(self):
        if self._world is not None:
            self._world.close()
            self._world = None
        self._needs_reset = True


# ------------------------------------------------------------------ input checks
def _parse_action(action) -> tuple[int, np.ndarray]:
    """Check an action and return (primitive, point as float32 (3,)); raise on anything odd."""
    if not isinstance(action, Mapping):
        raise TypeError(
            f"action must be a dict {{'primitive': 0 or 1, 'point': float32 array of shape (3,)}}, "
            f"got {type(action).__name__}"
        )
    keys = set(action)
    if keys != {"primitive", "point"}:
        raise ValueError(f"action must have exactly the keys 'primitive' and 'point', got {sorted(map(str, keys))}")
    prim = action["primitive"]
    prim_arr = np.asarray(prim)
    if prim_arr.shape != () or not np.issubdtype(prim_arr.dtype, np.integer):
        raise TypeError(f"action['primitive'] must be an integer, 0 (push) or 1 (grasp), got {prim!r}")
    prim = int(prim_arr)
    if prim not in (PUSH, GRASP):
        raise ValueError(f"action['primitive'] must be 0 (push) or 1 (grasp), got {prim}")
    point = action["point"]
    if type(point) is not np.ndarray:  # a subclass (a masked array, a matrix) may hide its values
        raise TypeError(f"action['point'] must be a numpy float32 array of shape (3,), got {type(point).__name__}")
    if point.shape != (3,):
        raise ValueError(f"action['point'] must have shape (3,), got {point.shape}")
    if point.dtype != np.float32:
        raise TypeError(f"action['point'] must have dtype float32, got {point.dtype}")
    if not np.all(np.isfinite(point)):
        raise ValueError(f"action['point'] must be finite, got {point.tolist()}")
    if np.any(np.abs(point) > 1.0):
        raise ValueError(f"action['point'] must lie in [-1, 1] on every axis, got {point.tolist()}")
    return prim, point


def _vector(value, n: int, where: str) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
        raise ValueError(f"{where} must be a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise TypeError(f"{where} must be a list of {n} numbers, got {value!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{where} must be finite, got {value!r}")
        out.append(float(v))
    return tuple(out)


def _parse_options(options, cfg: SceneConfig) -> tuple[list[BlockSpec] | None, int | None]:
    if options is None:
        return None, None
    if not isinstance(options, Mapping):
        raise TypeError(f"options must be a dict, got {type(options).__name__}")
    unknown = set(options) - OPTION_KEYS
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(map(str, unknown))}; expected any of {sorted(OPTION_KEYS)}")
    retry = options.get("retry_grasps", False)
    if not isinstance(retry, (bool, np.bool_)):
        raise ValueError(f"options['retry_grasps'] must be True or False, got {retry!r}")
    target = options.get("target")
    if target is not None and (isinstance(target, bool) or not isinstance(target, (int, np.integer)) or target < 0):
        raise ValueError(f"options['target'] must be a non-negative integer index into the scene, got {target!r}")
    scene = options.get("scene")
    if scene is None:
        if target is not None:
            raise ValueError("options['target'] needs options['scene']: it indexes the scripted blocks")
        return None, None
    if isinstance(scene, (str, bytes)) or not isinstance(scene, (list, tuple)) or not scene:
        raise ValueError("options['scene'] must be a non-empty list of blocks")
    specs = []
    lim = cfg.tray_half_extent_m
    for i, block in enumerate(scene):
        where = f"options['scene'][{i}]"
        if not isinstance(block, Mapping):
            raise TypeError(f"{where} must be a dict with keys half_extents, position, yaw, got {block!r}")
        unknown = set(block) - SCENE_BLOCK_KEYS
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {sorted(map(str, unknown))}; expected {sorted(SCENE_BLOCK_KEYS)}"
            )
        missing = {"half_extents", "position"} - set(block)
        if missing:
            raise ValueError(f"{where}: missing key(s) {sorted(missing)}")
        half = _vector(block["half_extents"], 3, f"{where}['half_extents']")
        if min(half) <= 0.002 or max(half) > 0.1:
            raise ValueError(f"{where}['half_extents'] must each lie in (0.002, 0.1] metres, got {list(half)}")
        pos = _vector(block["position"], 3, f"{where}['position']")
        if abs(pos[0]) > lim or abs(pos[1]) > lim or not (half[2] - 1e-3 <= pos[2] <= 0.5):
            raise ValueError(
                f"{where}['position'] must lie over the tray (|x|, |y| <= {lim}) with "
                f"{half[2]:.4f} <= z <= 0.5 (z = half height rests on the floor), got {list(pos)}"
            )
        yaw = block.get("yaw", 0.0)
        if (
            isinstance(yaw, bool)
            or not isinstance(yaw, (int, float, np.integer, np.floating))
            or not math.isfinite(yaw)
        ):
            raise ValueError(f"{where}['yaw'] must be a finite number (radians), got {yaw!r}")
        rgba = _vector(block.get("rgba", DEFAULT_RGBA), 4, f"{where}['rgba']")
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        specs.append(BlockSpec(half_extents=half, position=pos, orientation=q, rgba=rgba))
    if target is not None and target >= len(specs):
        raise ValueError(f"options['target'] must index the {len(specs)} scene blocks, got {target}")
    return specs, (None if target is None else int(target))
