"""What solving IK less often along a straight move would save, and what it would cost the
wrist's line: a diagnostic, not an option (the env solves every ``IK_KNOT_M`` = 1 cm).

For each knot spacing, the same ``--scenes`` scenes get a push and a grasp with
``jpg.sim.robot.IK_KNOT_M`` set to it, the spacings taking turns scene by scene; it prints each
spacing's median push and grasp time, each also as the median ratio to the first spacing's
on the same scene, the knots' IK solves per scene, and how far the wrist is from its
straight line between knots: the joint targets the move interpolates, put through the arm's
forward kinematics at eight points between every two knots, as the distance from the move's
line (median, 95th percentile, largest). Another spacing gives other joint targets at every
step, so other physics: this measures the time and the geometry only.

    python experiments/ik_knots.py [--scenes 20] [--knots 0.01,0.02,0.03]

The arm is put back as it was after every check; nothing here changes the env's code.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jpg.sim import robot as robot_mod
from jpg.sim.env import PushGraspEnv


def _line_distance(p, a, b) -> float:
    """Distance of point ``p`` from the line through ``a`` and ``b``."""
    d = b - a
    n = float(np.linalg.norm(d))
    if n == 0.0:
        return float(np.linalg.norm(p - a))
    return float(np.linalg.norm(np.cross(p - a, d / n)))


class _Recorder:
    """Each straight move of ``robot`` with its knots: (start, end, [(fraction, q), ...])."""

    def __init__(self, robot):
        self.robot, self.moves = robot, []
        self._plain_move, self._plain_ik = robot.move_linear, robot._ik

        def move_linear(start, end, *args, **kwargs):
            start, end = np.asarray(start, float), np.asarray(end, float)
            self.moves.append((start, end, [(0.0, np.asarray(robot._arm_targets, float))]))
            return self._plain_move(start, end, *args, **kwargs)

        def ik(wrist_pos, rounds=1):
            q = self._plain_ik(wrist_pos, rounds)
            if self.moves and rounds == 1:
                start, end, knots = self.moves[-1]
                d = end - start
                frac = float(np.dot(np.asarray(wrist_pos, float) - start, d) / max(float(np.dot(d, d)), 1e-12))
                if knots[-1][0] < frac <= 1.0 + 1e-9:
                    knots.append((frac, np.asarray(q, float)))
            return q

        robot.move_linear, robot._ik = move_linear, ik

    def deviations(self, pb) -> list[float]:
        """The wrist's distance from each move's line at eight points between its knots."""
        robot = self.robot
        saved = pb.saveState()
        out = []
        for start, end, knots in self.moves:
            for (_, q0), (_, q1) in zip(knots, knots[1:]):
                for s in np.linspace(0.0, 1.0, 10)[1:-1]:
                    q = q0 + (q1 - q0) * s
                    for j in range(7):
                        pb.resetJointState(robot.uid, j, float(q[j]))
                    wrist = np.asarray(pb.getLinkState(robot.uid, robot_mod.WRIST_LINK, computeForwardKinematics=1)[4])
                    out.append(_line_distance(wrist, start, end))
        pb.restoreState(saved)
        pb.removeState(saved)
        self.moves = []
        return out


def run(scenes: int, knots: tuple[float, ...]) -> list[dict[str, float]]:
    env = PushGraspEnv()
    recorder = _Recorder(env.world.robot)
    plain_knot = robot_mod.IK_KNOT_M
    stats = {k: {"push": [], "grasp": [], "solves": [], "dev": []} for k in knots}
    rng = np.random.default_rng(0)
    try:
        for i in range(scenes):
            point = rng.uniform(-1, 1, size=3).astype(np.float32)
            for k in knots if i % 2 == 0 else knots[::-1]:
                robot_mod.IK_KNOT_M = k
                env.reset(seed=10_000 + i)
                t0 = time.perf_counter()
                _, _, terminated, _, _ = env.step({"primitive": 0, "point": point})
                t1 = time.perf_counter()
                if not terminated:
                    env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
                stats[k]["push"].append(t1 - t0)
                stats[k]["grasp"].append(time.perf_counter() - t1 if not terminated else np.nan)
                stats[k]["solves"].append(sum(len(m[2]) - 1 for m in recorder.moves))
                stats[k]["dev"] += recorder.deviations(env.world.pb)
    finally:
        robot_mod.IK_KNOT_M = plain_knot
        env.close()
    rows = []
    first = stats[knots[0]]
    for k, s in stats.items():
        dev = np.asarray(s["dev"])
        push, grasp = np.asarray(s["push"]), np.asarray(s["grasp"])
        rows.append(
            {
                "knot_m": k,
                "push_ms": 1000 * float(np.median(push)),
                "grasp_ms": 1000 * float(np.nanmedian(grasp)),
                # the same scene's primitive at the first spacing, scene by scene
                "push_ratio": float(np.median(push / np.asarray(first["push"]))),
                "grasp_ratio": float(np.nanmedian(grasp / np.asarray(first["grasp"]))),
                "knot_solves_per_scene": float(np.mean(s["solves"])),
                "line_error_median_m": float(np.median(dev)),
                "line_error_p95_m": float(np.percentile(dev, 95)),
                "line_error_max_m": float(dev.max()),
            }
        )
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=20, help="scenes, each pushed and grasped at every spacing")
    parser.add_argument("--knots", default="0.01,0.02,0.03", help="knot spacings in metres, comma-separated")
    args = parser.parse_args(argv)
    knots = tuple(float(k) for k in args.knots.split(","))
    print(
        f"{'knot (cm)':>9s} {'push ms':>8s} {'grasp ms':>9s} {'push, paired':>13s} {'grasp, paired':>14s}"
        f" {'knot solves':>12s}  wrist off the line: median  p95  max (mm)"
    )
    for r in run(args.scenes, knots):
        print(
            f"{100 * r['knot_m']:9.1f} {r['push_ms']:8.1f} {r['grasp_ms']:9.1f} {r['push_ratio']:13.3f}"
            f" {r['grasp_ratio']:14.3f} {r['knot_solves_per_scene']:12.1f}"
            f"  {1000 * r['line_error_median_m']:25.4f} {1000 * r['line_error_p95_m']:7.4f}"
            f" {1000 * r['line_error_max_m']:7.4f}"
        )


if __name__ == "__main__":
    main()
