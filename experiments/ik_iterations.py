"""How many of PyBullet's IK iterations the arm's moves need: a diagnostic, not an option.

A push or a grasp solves inverse kinematics some 25 times (every centimetre of a straight
move, five times per teleport), with ``maxNumIterations=100`` and ``residualThreshold=1e-6``
(:meth:`jpg.sim.robot.Kuka._ik`); ``python -m jpg.bench env --profile`` puts those solves at
15-19 % of a push's or a grasp's time. This script records every solve the pushes and grasps
of ``--scenes`` scenes make (the joint state it starts from and its target), solves each again
from that state with fewer iterations, and prints, for each count, the time per solve, how many
solves end with the same angles as 100 iterations, and how far the wrist then is from the
target (forward kinematics of the solution):

    python experiments/ik_iterations.py [--scenes 10]

The arm is put back as it was after every solve; nothing here changes the env.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jpg.sim.env import PushGraspEnv

ITERATIONS = (100, 50, 30, 20, 10)


def record(scenes: int) -> tuple[PushGraspEnv, list[tuple[tuple, dict, list[float]]]]:
    """The env, and every IK solve of a push and a grasp on each of ``scenes`` scenes: the
    call's arguments and the arm's joint angles it started from."""
    env = PushGraspEnv()
    robot, pb = env.world.robot, env.world.pb
    plain = pb.calculateInverseKinematics
    joints = range(pb.getNumJoints(robot.uid))
    solves = []

    def recorded(*args, **kwargs):
        solves.append((args, kwargs, [pb.getJointState(robot.uid, j)[0] for j in joints]))
        return plain(*args, **kwargs)

    pb.__dict__["calculateInverseKinematics"] = recorded
    rng = np.random.default_rng(0)
    try:
        for i in range(scenes):
            env.reset(seed=10_000 + i)
            point = rng.uniform(-1, 1, size=3).astype(np.float32)
            _, _, terminated, _, _ = env.step({"primitive": 0, "point": point})
            if not terminated:
                env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
    finally:
        pb.__dict__["calculateInverseKinematics"] = plain
    return env, solves


def compare(env: PushGraspEnv, solves, iterations=ITERATIONS) -> list[dict[str, float]]:
    """For each iteration count: ms per solve, the share of solves equal to 100 iterations',
    and the wrist's distance from the target (median, 95th percentile, largest; metres)."""
    robot, pb = env.world.robot, env.world.pb
    solve = pb.calculateInverseKinematics
    saved = pb.saveState()

    def from_state(args, kwargs, start, n):
        for j, q in enumerate(start):
            pb.resetJointState(robot.uid, j, q)
        t0 = time.perf_counter()
        out = solve(*args, **dict(kwargs, maxNumIterations=n))
        return np.asarray(out), time.perf_counter() - t0

    rows = []
    reference = [from_state(a, k, s, 100)[0] for a, k, s in solves]
    for n in iterations:
        errors, seconds, same = [], [], 0
        for (args, kwargs, start), ref in zip(solves, reference):
            q, dt = from_state(args, kwargs, start, n)
            seconds.append(dt)
            same += bool(np.array_equal(q, ref))
            for j in range(7):
                pb.resetJointState(robot.uid, j, q[j])
            wrist = pb.getLinkState(robot.uid, args[1], computeForwardKinematics=1)[4]
            errors.append(float(np.linalg.norm(np.subtract(wrist, args[2]))))
        e = np.asarray(errors)
        rows.append(
            {
                "iterations": n,
                "ms_per_solve": 1000 * float(np.median(seconds)),
                "same_as_100": same / len(solves),
                "wrist_error_median_m": float(np.median(e)),
                "wrist_error_p95_m": float(np.percentile(e, 95)),
                "wrist_error_max_m": float(e.max()),
            }
        )
    pb.restoreState(saved)
    pb.removeState(saved)
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=10, help="scenes whose push and grasp are recorded")
    args = parser.parse_args(argv)
    env, solves = record(args.scenes)
    print(f"{len(solves)} IK solves from {args.scenes} pushes and grasps")
    print(f"{'iterations':>10s} {'ms/solve':>9s} {'same as 100':>12s}  wrist error: median     p95     max (mm)")
    for r in compare(env, solves):
        print(
            f"{r['iterations']:10d} {r['ms_per_solve']:9.3f} {100 * r['same_as_100']:11.0f}%"
            f"  {1000 * r['wrist_error_median_m']:19.4f} {1000 * r['wrist_error_p95_m']:7.4f}"
            f" {1000 * r['wrist_error_max_m']:7.4f}"
        )
    env.close()


if __name__ == "__main__":
    main()
