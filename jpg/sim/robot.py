"""The KUKA iiwa with its two-finger gripper (``kuka_iiwa/kuka_with_gripper2.sdf``).

Geometry measured on this model:

* link 6 is the wrist; pointing down is the quaternion (0, -1, 0, 0);
* joint 7 turns the gripper about the wrist axis; at angle ``t`` the jaw closes along
  (-cos t, sin t) and the jaw's centre sits 2.18 cm off the wrist axis, at
  wrist_xy + 0.0218 (sin t, cos t);
* finger joints 8 (target -a) and 11 (+a) open the jaw, about 0.3 rad open, 0 closed;
  the fingertip joints 10 and 13 are held at 0; the tips' opening is ~0.0069 + 0.372 a;
* the fingertips' lowest point lies 0.2796 - 0.11 a^2 below the wrist.

Free-space moves are teleports (inverse kinematics, then ``resetJointState`` with
matching motor targets), which is what makes the primitives fast; every move that can
touch a block is simulated.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

KUKA_SDF = "kuka_iiwa/kuka_with_gripper2.sdf"
WRIST_LINK = 6
GRIPPER_YAW_JOINT = 7
FINGER_JOINTS = (8, 11)  # targets (-a, +a)
TIP_JOINTS = (10, 13)
TIP_LINKS = (10, 13)
ARM_JOINTS = tuple(range(7))
NUM_JOINTS = 14
WRIST_DOWN = (0.0, -1.0, 0.0, 0.0)
JAW_OFFSET_M = 0.0218
TIP_DROP_M = 0.2796  # fingertip end below the wrist at a = 0
TIP_DROP_QUAD = 0.11  # ... minus this times a^2
TIP_HALF_THICKNESS_M = 0.009  # closed fingertips, across the jaw axis, at their lowest 2 cm

# The IK seed: a reach-down pose over the floor's centre. Solving from it (rather than
# from the upright park pose) and folding each angle into the joint limits keeps the
# solutions on one branch, elbow up, across the whole reachable floor.
IK_SEED = (0.0, 1.02, 0.0, -1.55, 0.0, 0.58, 0.0)
IK_ROUNDS = 3
IK_KNOT_M = 0.01  # move_linear solves IK every centimetre and interpolates the joints between
JOINT_MARGIN = 0.02

ARM_FORCE_N = 300.0
ARM_POSITION_GAIN = 0.3  # PyBullet default 0.1 lags ~1.4 cm behind a 0.5 m/s target
TIP_FORCE_NM = 2.0


# The motor commands' joint lists and constant vectors, built once (sent every step).
_ARM_AND_YAW = [*ARM_JOINTS, GRIPPER_YAW_JOINT]
_FINGERS_AND_TIPS = [*FINGER_JOINTS, *TIP_JOINTS]
_ARM_FORCES = [ARM_FORCE_N] * len(_ARM_AND_YAW)
_ARM_GAINS = [ARM_POSITION_GAIN] * len(_ARM_AND_YAW)


def tip_drop(angle: float) -> float:
    """Vertical distance from the wrist down to the fingertips' end at finger angle ``angle``."""
    return TIP_DROP_M - TIP_DROP_QUAD * angle * angle


def jaw_angle_for_axis(axis_yaw: float) -> float:
    """Gripper joint angle whose jaw closes along the xy direction at ``axis_yaw``.

    The jaw closes along (-cos t, sin t), i.e. along yaw pi - t; either sign of the
    axis works, so the angle is folded into [-pi/2, pi/2] to keep the wrist's turn short.
    """
    t = math.pi - axis_yaw
    return (t + math.pi / 2) % math.pi - math.pi / 2


def wrist_xy_for_jaw(jaw_xy: np.ndarray, t: float) -> np.ndarray:
    """Wrist position that puts the jaw's centre at ``jaw_xy`` with the gripper at angle ``t``."""
    return np.asarray(jaw_xy, dtype=float) - JAW_OFFSET_M * np.array([math.sin(t), math.cos(t)])


class Kuka:
    """The arm, driven through one PyBullet client ``pb`` (a ``BulletClient``)."""

    def __init__(self, pb, base_position, step: Callable[[], None]):
        self.pb = pb
        self._step = step
        self.uid = pb.loadSDF(KUKA_SDF)[0]
        pb.resetBasePositionAndOrientation(self.uid, base_position, (0, 0, 0, 1))
        self.finger_angle = 0.0
        self.gripper_yaw = 0.0
        self._finger_force = 5.0
        self._arm_targets = [0.0] * 7
        self._colors = {d[1]: list(d[7]) for d in pb.getVisualShapeData(self.uid)}
        limits = [pb.getJointInfo(self.uid, j)[8:10] for j in ARM_JOINTS]
        self._lo = np.array([lo for lo, _ in limits]) + JOINT_MARGIN
        self._hi = np.array([hi for _, hi in limits]) - JOINT_MARGIN
        self.park()

    # ----------------------------------------------------------------- joints
    def _ik(self, wrist_pos, rounds: int = 1) -> list[float]:
        """Arm joint angles (7) that put the wrist at ``wrist_pos`` pointing down.

        PyBullet's solver starts from the arm's current joint state and knows nothing of
        the joint limits (the simulation enforces them), so each round's angles are
        wrapped into (-pi, pi] and clipped inside the limits; for more than one round the
        joints are reset to the previous round's answer first (only for teleports).
        """
        q = None
        for _ in range(rounds):
            if q is not None:
                self._set_arm(q)
            sol = self.pb.calculateInverseKinematics(
                self.uid, WRIST_LINK, list(wrist_pos), WRIST_DOWN, maxNumIterations=100, residualThreshold=1e-6
            )
            q = (np.asarray(sol[:7]) + math.pi) % (2 * math.pi) - math.pi
            q = np.clip(q, self._lo, self._hi)
        return [float(v) for v in q]

    def _set_arm(self, q) -> None:
        for j, v in enumerate(q):
            self.pb.resetJointState(self.uid, j, v)

    def _command(self) -> None:
        pb = self.pb
        pb.setJointMotorControlArray(
            self.uid,
            _ARM_AND_YAW,
            pb.POSITION_CONTROL,
            targetPositions=self._arm_targets + [self.gripper_yaw],
            forces=_ARM_FORCES,
            positionGains=_ARM_GAINS,
        )
        a = self.finger_angle
        pb.setJointMotorControlArray(
            self.uid,
            _FINGERS_AND_TIPS,
            pb.POSITION_CONTROL,
            targetPositions=[-a, a, 0.0, 0.0],
            forces=[self._finger_force] * 2 + [TIP_FORCE_NM] * 2,
        )

    def _reset_joints(self, arm_q) -> None:
        pb = self.pb
        self._set_arm(arm_q)
        pb.resetJointState(self.uid, GRIPPER_YAW_JOINT, self.gripper_yaw)
        a = self.finger_angle
        for j, q in zip(FINGER_JOINTS + TIP_JOINTS, (-a, a, 0.0, 0.0)):
            pb.resetJointState(self.uid, j, q)
        self._arm_targets = list(arm_q)
        self._command()

    def park(self) -> None:
        """Teleport upright (all joints 0), fingers closed: out of the camera's view."""
        self.finger_angle = 0.0
        self.gripper_yaw = 0.0
        self._reset_joints([0.0] * 7)

    def teleport(self, wrist_pos, gripper_yaw: float, finger_angle: float) -> None:
        """Put the wrist at ``wrist_pos`` pointing down, through free space (no simulation).

        The caller makes sure the pose overlaps nothing. IK is solved from ``IK_SEED``,
        then refined twice after resetting the joints, which takes the error below 0.01 mm
        wherever the pose is reachable.
        """
        self.gripper_yaw = gripper_yaw
        self.finger_angle = finger_angle
        self._set_arm(IK_SEED)
        q = self._ik(wrist_pos, rounds=IK_ROUNDS)
        for _ in range(2):
            self._reset_joints(q)
            q = self._ik(wrist_pos)
        self._reset_joints(q)

    def wrist_position(self) -> np.ndarray:
        return np.array(self.pb.getLinkState(self.uid, WRIST_LINK, computeForwardKinematics=1)[4])

    # ---------------------------------------------------------------- motions
    def move_linear(self, start, end, speed_mps: float, dt: float, until=None) -> int:
        """Drive the wrist along the straight segment ``start``-``end`` at ``speed_mps``.

        The joint targets of every simulation step lie on the segment: IK is solved at
        knots ``IK_KNOT_M`` apart along it (a solve of 100 iterations costs about 1.3
        steps, ``python -m jpg.bench env --profile``) and the targets in between are
        interpolated in joint space, which over a centimetre keeps the wrist on the line
        to within micrometres. ``until(step)`` may end the motion early by returning
        True. Returns the number of steps simulated.
        """
        start = np.asarray(start, float)
        end = np.asarray(end, float)
        per_step = speed_mps * dt
        n = max(1, int(math.ceil(np.linalg.norm(end - start) / per_step)))
        every = max(1, int(IK_KNOT_M / per_step))  # steps between two IK solves
        lo, q_lo = 0, np.asarray(self._arm_targets, float)
        hi, q_hi = 0, q_lo
        for i in range(1, n + 1):
            if i > hi:  # the next knot: solved from the arm's state here
                lo, q_lo = hi, q_hi
                hi = min(lo + every, n)
                q_hi = np.asarray(self._ik(start + (end - start) * (hi / n)))
            q = q_lo + (q_hi - q_lo) * ((i - lo) / (hi - lo))
            self._arm_targets = q.tolist()
            self._command()
            self._step()
            if until is not None and until(i):
                return i
        return n

    def hold(self, steps: int, until=None) -> int:
        """Simulate ``steps`` steps with the current motor targets."""
        self._command()
        for i in range(1, steps + 1):
            self._step()
            if until is not None and until(i):
                return i
        return steps

    def set_fingers(self, angle: float, force_nm: float) -> None:
        self.finger_angle = angle
        self._finger_force = force_nm
        self._command()

    def finger_joint_angle(self) -> float:
        """The current jaw opening angle (mean of both finger joints)."""
        left = self.pb.getJointState(self.uid, FINGER_JOINTS[0])[0]
        right = self.pb.getJointState(self.uid, FINGER_JOINTS[1])[0]
        return 0.5 * (right - left)

    def tips_touch(self, body: int) -> bool:
        """Whether both fingertip links are in contact with ``body``."""
        return all(len(self.pb.getContactPoints(bodyA=self.uid, bodyB=body, linkIndexA=link)) > 0 for link in TIP_LINKS)

    def set_visible(self, visible: bool) -> None:
        """Show or hide every link (hidden links cost nothing to render)."""
        for link, rgba in self._colors.items():
            self.pb.changeVisualShape(self.uid, link, rgbaColor=rgba if visible else [0, 0, 0, 0])
