"""The PyBullet world: tray, KUKA, camera and the clutter of blocks, plus the two primitives.

This is the only layer that talks to PyBullet (with ``robot.py`` and ``camera.py``);
the gymnasium env on top of it (``env.py``) validates input and keeps the episode.

Frame: the world frame *is* the tray frame: origin at the centre of the tray floor's
top surface, z up, metres. The arm's base stands 0.65 m behind the floor's centre
and 0.255 m above it, the layout whose reach and grasp success were measured.
"""

from __future__ import annotations

import contextlib
import math
import weakref
from dataclasses import dataclass

import numpy as np

from jpg.sim.bullet import Client, pybullet, pybullet_data, quiet_c_output
from jpg.sim.camera import Camera
from jpg.sim.config import SceneConfig
from jpg.sim.robot import TIP_HALF_THICKNESS_M, Kuka, jaw_angle_for_axis, tip_drop, wrist_xy_for_jaw

ARM_BASE = (-0.65, 0.0, 0.255)
TRAY_RGBA = (0.55, 0.45, 0.35, 1.0)
# Shapes are created once per distinct size and reused; past this many PyBullet's shape
# tables are rebuilt from scratch (only scripted scenes with ever-new sizes get there).
MAX_CACHED_SHAPES = 2000
REBUILD_EVERY_CLEARS = 250  # rebuild the world after this many scenes (memory; see clear_blocks)
# Radius around a descent point inside which blocks decide the safe approach height.
APPROACH_RADIUS_M = 0.08
APPROACH_MARGIN_M = 0.015


def push_direction(centre_xy, contact_xy, cfg) -> np.ndarray:
    """The unit xy vector a push travels along (``PushConfig.direction``): away from the
    target's centre through the contact point ("radial"; ``fixed_direction`` within
    ``radial_min_m`` of the centre), or always ``fixed_direction`` ("fixed")."""
    radial = np.asarray(contact_xy, float) - np.asarray(centre_xy, float)
    if cfg.direction == "radial" and np.linalg.norm(radial) >= cfg.radial_min_m:
        return radial / np.linalg.norm(radial)
    direction = np.asarray(cfg.fixed_direction, float)
    return direction / np.linalg.norm(direction)


@dataclass(frozen=True)
class BlockSpec:
    """One block: half extents (x, y, z) in its own frame, pose, colour."""

    half_extents: tuple[float, float, float]
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # quaternion (x, y, z, w)
    rgba: tuple[float, float, float, float]


@dataclass
class PushResult:
    start: np.ndarray  # (3,) where the fingertips came down, tray frame
    end: np.ndarray  # (3,) where they would be after the full travel
    direction: np.ndarray  # (2,) unit xy
    reached_depth: bool  # whether the tips got down to the requested height


@dataclass
class GraspResult:
    success: bool
    lift_m: float  # how far the target rose above its height before the grasp
    both_tips: bool  # both fingertips touched the target at the top of the lift


class World:
    """One PyBullet client with the tray, the arm, the camera and the current blocks."""

    def __init__(self, cfg: SceneConfig):
        self.cfg = cfg
        with quiet_c_output():
            self.pb = Client(connection_mode=pybullet.DIRECT)
            # New clutter is dropped and settled in a client of its own with the tray and no
            # arm (the parked arm touches nothing but costs a third of every step), then the
            # blocks are created here at the poses and velocities they came to rest with.
            self.scene_pb = Client(connection_mode=pybullet.DIRECT)
        # Disconnected by close(), when the world is collected, or at interpreter exit,
        # before the modules that BulletClient.__del__ needs are torn down.
        self._disconnect = weakref.finalize(self, _disconnect, self.pb, self.scene_pb)
        self.rebuild()

    # ------------------------------------------------------------ building
    def _setup(self, pb) -> None:
        pb.resetSimulation()
        pb.setAdditionalSearchPath(pybullet_data.getDataPath())
        pb.setGravity(0, 0, -9.81)
        pb.setTimeStep(self.cfg.timestep_s)
        pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, solverResidualThreshold=0.0)
        self._make_tray(pb)

    def rebuild(self) -> None:
        """Both clients reset and built again, blocks gone: as a new World."""
        for pb in (self.pb, self.scene_pb):
            self._setup(pb)
        self._shapes: dict[tuple, tuple[int, int]] = {}
        self._scene_shapes: dict[tuple, int] = {}
        self.blocks: list[int] = []
        self._clears = 0
        self.robot = Kuka(self.pb, ARM_BASE, self.pb.stepSimulation)
        self.camera = Camera(self.pb, self.cfg.camera)

    def _make_tray(self, pb) -> None:
        """A flat floor (top at z = 0) with four walls, built of boxes."""
        cfg = self.cfg
        h = cfg.tray_half_extent_m
        t, wall = 0.01, cfg.tray_wall_height_m
        parts = [((h + t, h + t, t), (0, 0, -t))]
        if wall > 0:
            parts += [
                ((t / 2, h + t, wall / 2), (h + t / 2, 0, wall / 2)),
                ((t / 2, h + t, wall / 2), (-h - t / 2, 0, wall / 2)),
                ((h, t / 2, wall / 2), (0, h + t / 2, wall / 2)),
                ((h, t / 2, wall / 2), (0, -h - t / 2, wall / 2)),
            ]
        col = pb.createCollisionShapeArray(
            [pb.GEOM_BOX] * len(parts),
            halfExtents=[p[0] for p in parts],
            collisionFramePositions=[p[1] for p in parts],
        )
        vis = pb.createVisualShapeArray(
            [pb.GEOM_BOX] * len(parts),
            halfExtents=[p[0] for p in parts],
            visualFramePositions=[p[1] for p in parts],
            rgbaColors=[TRAY_RGBA] * len(parts),
        )
        tray = pb.createMultiBody(0, col, vis, basePosition=(0, 0, 0))
        pb.changeDynamics(tray, -1, lateralFriction=1.0)
        if pb is self.pb:
            self.tray = tray

    def _shape(self, half_extents) -> tuple[int, int]:
        key = tuple(round(float(v), 6) for v in half_extents)
        if key not in self._shapes:
            col = self.pb.createCollisionShape(self.pb.GEOM_BOX, halfExtents=key)
            vis = self.pb.createVisualShape(self.pb.GEOM_BOX, halfExtents=key, rgbaColor=[1, 1, 1, 1])
            self._shapes[key] = (col, vis)
        return self._shapes[key]

    # -------------------------------------------------------------- blocks
    def clear_blocks(self) -> None:
        for uid in self.blocks:
            self.pb.removeBody(uid)
        self.blocks = []
        self._clears += 1
        # PyBullet keeps memory for every body it made until the simulation is reset: rebuild
        # now and then (the same seed gives the same bits either way: block ids are reused)
        if len(self._shapes) > MAX_CACHED_SHAPES or self._clears % REBUILD_EVERY_CLEARS == 0:
            self.rebuild()

    def add_block(self, spec: BlockSpec, velocity=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))) -> int:
        col, vis = self._shape(spec.half_extents)
        uid = self.pb.createMultiBody(
            self.cfg.blocks.mass_kg, col, vis, basePosition=spec.position, baseOrientation=spec.orientation
        )
        self.pb.changeVisualShape(uid, -1, rgbaColor=spec.rgba)
        self.pb.changeDynamics(uid, -1, lateralFriction=self.cfg.blocks.lateral_friction)
        if velocity != ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)):
            self.pb.resetBaseVelocity(uid, *velocity)
        self.blocks.append(uid)
        return uid

    def random_blocks(self, rng: np.random.Generator) -> list[BlockSpec]:
        """Sizes, drop poses and colours of a random clutter, all drawn from ``rng``."""
        b = self.cfg.blocks
        step = b.size_step_m

        def size(lo_hi):
            lo, hi = lo_hi
            n = int(math.floor((hi - lo) / step + 1e-9))
            return lo + step * rng.integers(0, n + 1)

        specs = []
        for _ in range(b.count):
            narrow = size(b.narrow_m)
            long = max(size(b.long_m), narrow)
            height = size(b.height_m)
            xy = rng.uniform(-b.drop_half_extent_m, b.drop_half_extent_m, size=2)
            if b.orientation == "full":
                q = rng.normal(size=4)
                q = q / np.linalg.norm(q)
            else:
                yaw = rng.uniform(-math.pi, math.pi)
                q = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
            rgba = (*rng.uniform(0.1, 1.0, size=3), 1.0)
            specs.append(
                BlockSpec(
                    half_extents=(narrow / 2, long / 2, height / 2),
                    position=(float(xy[0]), float(xy[1]), b.drop_height_m),
                    orientation=tuple(float(v) for v in q),
                    rgba=tuple(float(v) for v in rgba),
                )
            )
        return specs

    def drop(self, specs: list[BlockSpec]) -> int:
        """Drop the blocks one after another, then settle; returns the steps simulated.

        A block appears every ``drop_interval_steps`` at its drop height, or just above
        whatever is already under it (the pile, or the block still falling) so that no
        two blocks ever overlap when they appear. Simulated in the arm-free scene client.
        """
        b, pb = self.cfg.blocks, self.scene_pb
        steps, uids = 0, []
        self._fresh_scene_client()
        try:
            for i, spec in enumerate(specs):
                if i:
                    for _ in range(b.drop_interval_steps):
                        pb.stepSimulation()
                    steps += b.drop_interval_steps
                r = float(np.linalg.norm(spec.half_extents))  # any orientation fits in this sphere
                x, y, z = spec.position
                for uid in uids:
                    lo, hi = pb.getAABB(uid)
                    if lo[0] - r <= x <= hi[0] + r and lo[1] - r <= y <= hi[1] + r and lo[2] - r <= z:
                        z = max(z, hi[2] + r + 0.002)
                uids.append(self._scene_block(BlockSpec(spec.half_extents, (x, y, z), spec.orientation, spec.rgba)))
            steps += self.settle(pb, uids)
            self._bring_over(specs, uids)
        finally:
            for uid in uids:
                pb.removeBody(uid)
        return steps

    def place(self, specs: list[BlockSpec]) -> int:
        """Create all blocks at once at their given poses, then settle (in the scene client)."""
        uids = []
        self._fresh_scene_client()
        try:
            uids = [self._scene_block(spec) for spec in specs]
            steps = self.settle(self.scene_pb, uids)
            self._bring_over(specs, uids)
        finally:
            for uid in uids:
                self.scene_pb.removeBody(uid)
        return steps

    def _fresh_scene_client(self) -> None:
        """Empty the scene client (tray only): PyBullet keeps memory for every body it ever
        made, and a reset of the simulation is what gives it back."""
        self._setup(self.scene_pb)
        self._scene_shapes = {}

    def _scene_block(self, spec: BlockSpec) -> int:
        self._shape(spec.half_extents)
        key = tuple(round(float(v), 6) for v in spec.half_extents)
        pb = self.scene_pb
        if key not in self._scene_shapes:
            self._scene_shapes[key] = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=key)
        col = self._scene_shapes[key]
        uid = pb.createMultiBody(self.cfg.blocks.mass_kg, col, -1, spec.position, spec.orientation)
        pb.changeDynamics(uid, -1, lateralFriction=self.cfg.blocks.lateral_friction)
        return uid

    def _bring_over(self, specs: list[BlockSpec], scene_uids: list[int]) -> None:
        """Create the scene client's blocks here, with their poses and velocities."""
        pb = self.scene_pb
        for spec, uid in zip(specs, scene_uids):
            pos, orn = pb.getBasePositionAndOrientation(uid)
            lin, ang = pb.getBaseVelocity(uid)
            self.add_block(BlockSpec(spec.half_extents, pos, orn, spec.rgba), (tuple(lin), tuple(ang)))

    def at_rest(self, pb=None, uids=None) -> bool:
        s = self.cfg.settle
        pb = self.pb if pb is None else pb
        for uid in self.blocks if uids is None else uids:
            lin, ang = pb.getBaseVelocity(uid)
            if lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2 > s.linear_mps**2:
                return False
            if ang[0] ** 2 + ang[1] ** 2 + ang[2] ** 2 > s.angular_radps**2:
                return False
        return True

    def settle(self, pb=None, uids=None) -> int:
        """Step until every block is at rest (checked every few steps), at most ``max_steps``.

        ``pb``/``uids``: another client and its blocks (default: this world's).
        """
        s = self.cfg.settle
        pb = self.pb if pb is None else pb
        for i in range(1, s.max_steps + 1):
            pb.stepSimulation()
            if i >= s.min_steps and i % s.check_every == 0 and self.at_rest(pb, uids):
                return i
        return s.max_steps

    def pose(self, uid: int) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.pb.getBasePositionAndOrientation(uid)
        return np.array(pos), np.array(quat)

    def in_workspace(self, uid: int) -> bool:
        pos, _ = self.pose(uid)
        w = self.cfg.workspace_half_extent_m
        return abs(pos[0]) <= w and abs(pos[1]) <= w and pos[2] > -0.02

    def _approach_height(self, xy, exclude=()) -> float:
        """The highest block top near ``xy`` (or the floor): a safe height to come down to."""
        top = 0.0
        for uid in self.blocks:
            if uid in exclude:
                continue
            lo, hi = self.pb.getAABB(uid)
            # distance from xy to the block's footprint rectangle
            dx = max(lo[0] - xy[0], 0.0, xy[0] - hi[0])
            dy = max(lo[1] - xy[1], 0.0, xy[1] - hi[1])
            if dx * dx + dy * dy < APPROACH_RADIUS_M**2:
                top = max(top, hi[2])
        return top

    # ---------------------------------------------------------- primitives
    def push(self, target: int, offset: np.ndarray) -> PushResult:
        """Push with the closed gripper from ``target``'s centre + ``offset`` (metres, (3,)).

        The fingertips come down at the contact point and travel ``push.length_m``
        horizontally; the arm then lifts, parks, and the scene settles.
        """
        cfg = self.cfg.push
        robot = self.robot
        dt = self.cfg.timestep_s
        centre, _ = self.pose(target)
        contact = centre + offset
        contact[2] = max(contact[2], cfg.floor_clearance_m)
        direction = push_direction(centre[:2], contact[:2], cfg)
        # The jaw axis across the travel, so the closed fingers lead with their broad side;
        # the fingertips come down just behind the contact point, so that their leading
        # face starts at it.
        t = jaw_angle_for_axis(math.atan2(direction[1], direction[0]) + math.pi / 2)
        drop = tip_drop(0.0)
        wrist_xy = wrist_xy_for_jaw(contact[:2] - (TIP_HALF_THICKNESS_M + 0.002) * direction, t)
        above = max(self._approach_height(contact[:2]), contact[2]) + APPROACH_MARGIN_M
        start = np.array([wrist_xy[0], wrist_xy[1], above + drop])
        down = np.array([wrist_xy[0], wrist_xy[1], contact[2] + drop])
        robot.teleport(start, t, 0.0)
        robot.set_fingers(0.0, self.cfg.grasp.finger_force_nm)
        robot.move_linear(start, down, speed_mps=2 * cfg.speed_mps, dt=dt)
        robot.hold(4)
        reached = abs(robot.wrist_position()[2] - down[2]) < 0.005
        end = down.copy()
        end[:2] += cfg.length_m * direction
        robot.move_linear(down, end, speed_mps=cfg.speed_mps, dt=dt)
        robot.hold(6)
        here = robot.wrist_position()
        robot.move_linear(here, here + np.array([0, 0, 0.04]), speed_mps=4 * cfg.speed_mps, dt=dt)
        robot.park()
        self.settle()
        contact_end = contact.copy()
        contact_end[:2] += cfg.length_m * direction
        return PushResult(start=contact, end=contact_end, direction=direction, reached_depth=reached)

    def grasp(self, target: int) -> GraspResult:
        """Top-down grasp of ``target`` across its narrow horizontal side, then lift."""
        cfg = self.cfg.grasp
        robot = self.robot
        dt = self.cfg.timestep_s
        centre, quat = self.pose(target)
        axis_xy, width = self._narrow_axis(target, quat)
        t = jaw_angle_for_axis(math.atan2(axis_xy[1], axis_xy[0]))
        lo, hi = self.pb.getAABB(target)
        top = hi[2]
        tips_z = max(top - cfg.depth_m, 0.003)
        # The fingers stop on the block at about this angle; the tips sink as they close.
        close_angle = max((width - 0.0073) / 0.37, 0.0)
        wrist_xy = wrist_xy_for_jaw(centre[:2], t)
        wrist_z = tips_z + tip_drop(close_angle)
        above = max(self._approach_height(centre[:2]), top) + APPROACH_MARGIN_M + tip_drop(cfg.open_angle_rad)
        start = np.array([wrist_xy[0], wrist_xy[1], above])
        down = np.array([wrist_xy[0], wrist_xy[1], wrist_z])
        robot.teleport(start, t, cfg.open_angle_rad)
        robot.set_fingers(cfg.open_angle_rad, cfg.finger_force_nm)
        robot.move_linear(start, down, speed_mps=0.5, dt=dt)
        robot.hold(8)
        robot.set_fingers(0.0, cfg.finger_force_nm)
        last = [robot.finger_joint_angle()]

        def closed(i):
            if i % 4:
                return False
            a = robot.finger_joint_angle()
            done = i >= 16 and abs(a - last[0]) < 2e-3
            last[0] = a
            return done

        robot.hold(120, until=closed)
        z0 = centre[2]
        here = robot.wrist_position()
        robot.move_linear(here, here + np.array([0, 0, cfg.lift_m]), speed_mps=0.5, dt=dt)
        robot.hold(10)
        z1 = self.pose(target)[0][2]
        both = robot.tips_touch(target)
        success = (z1 - z0) >= cfg.success_height_m and both
        if success:
            self.pb.removeBody(target)
            self.blocks.remove(target)
        robot.park()
        return GraspResult(success=bool(success), lift_m=float(z1 - z0), both_tips=bool(both))

    def _narrow_axis(self, uid: int, quat) -> tuple[np.ndarray, float]:
        """The block's narrow horizontal axis (unit xy) and its width along it.

        Of the box's three axes the one closest to vertical is its height; of the other
        two, the one with the smaller extent is the narrow side the jaw closes across.
        """
        rot = np.array(self.pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        half = np.array(self.pb.getCollisionShapeData(uid, -1)[0][3]) / 2
        up = int(np.argmax(np.abs(rot[2])))
        others = [i for i in range(3) if i != up]
        narrow = min(others, key=lambda i: half[i])
        axis = rot[:2, narrow]
        norm = np.linalg.norm(axis)
        if norm < 1e-6:  # degenerate: fall back to the other horizontal axis
            narrow = [i for i in others if i != narrow][0]
            axis, norm = rot[:2, narrow], np.linalg.norm(rot[:2, narrow])
        return axis / norm, float(2 * half[narrow])

    # --------------------------------------------------------------- views
    def capture(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """rgb, depth, segmentation from the overhead camera, with the arm hidden."""
        self.robot.set_visible(False)
        try:
            return self.camera.capture()
        finally:
            self.robot.set_visible(True)

    def render(self) -> np.ndarray:
        return self.camera.render(self.cfg.camera.render_size)

    def close(self) -> None:
        if self.pb is not None:
            self._disconnect()
            self.pb = None


def _disconnect(*clients) -> None:
    for pb in clients:
        with contextlib.suppress(Exception):  # already gone: nothing to do
            pb.disconnect()
