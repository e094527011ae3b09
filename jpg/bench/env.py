"""The simulator: reset, push, grasp, capture and render times, in milliseconds and in floors."""

from __future__ import annotations

import gc
import inspect
import time

import numpy as np

import jpg
from jpg.bench.common import _median_ms, _rss_mb
from jpg.progress import bar as progress_bar
from jpg.sim.bullet import bullet_client, pybullet
from jpg.sim.env import PushGraspEnv

FLOOR_STEPS = 240  # one simulated second at 240 Hz


def _floor_s(env) -> float:
    """One *floor*: the time of ``FLOOR_STEPS`` bare ``stepSimulation`` calls and one
    observation capture on ``env``'s own client (a scene at rest, nothing else)."""
    pb = env.world.pb
    t0 = time.perf_counter()
    for _ in range(FLOOR_STEPS):
        pb.stepSimulation()
    env.world.capture()
    return time.perf_counter() - t0


def bench_env(repeats: int = 30, memory_resets: int = 10_000, progress: bool = True) -> dict[str, float]:
    """Reset (drop + settle), push, grasp, observation capture and render times, each also
    in *floors* (:func:`_floor_s`, timed on a second env holding the same scene right after
    the primitive it divides; the median of those paired ratios); memory growth of one env
    over ``memory_resets`` resets."""
    import gymnasium as gym

    env = gym.make(jpg.ENV_ID, render_mode="rgb_array").unwrapped
    floor_env = PushGraspEnv()
    rng = np.random.default_rng(0)
    t = {k: [] for k in ("reset", "push", "grasp", "capture", "render", "floor")}
    ratio = {k: [] for k in ("reset", "push", "grasp")}

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        t[name].append(time.perf_counter() - t0)
        floor = _floor_s(floor_env)
        t["floor"].append(floor)
        if name in ratio:
            ratio[name].append(t[name][-1] / floor)
        return out

    for i in progress_bar(range(repeats), desc="env: reset/push/grasp", progress=progress):
        seed = 10_000 + i
        floor_env.reset(seed=seed)
        timed("reset", lambda seed=seed: env.reset(seed=seed))
        point = rng.uniform(-1, 1, size=3).astype(np.float32)
        _, _, terminated, _, _ = timed("push", lambda point=point: env.step({"primitive": 0, "point": point}))
        timed("capture", env.world.capture)
        timed("render", env.render)
        if not terminated:
            timed("grasp", lambda: env.step({"primitive": 1, "point": np.zeros(3, np.float32)}))
    floor_env.close()
    # Memory: warm up, then count growth over many resets of the same env.
    for i in range(20):
        env.reset(seed=i)
    gc.collect()
    before = _rss_mb()
    for i in progress_bar(range(memory_resets), desc="env: memory over resets", progress=progress):
        env.reset(seed=20_000 + i)
    gc.collect()
    growth = _rss_mb() - before
    env.close()
    out = {f"{k}_ms": _median_ms(v) for k, v in t.items()}
    out |= {f"{k}_floors": float(np.median(v)) if v else float("nan") for k, v in ratio.items()}
    out |= {"memory_growth_mb": float(growth), "memory_resets": float(memory_resets), "repeats": float(repeats)}
    return out


# where a primitive's time goes ------------------------------------------------------------
_PARTS = {
    "stepSimulation": "physics steps",
    "calculateInverseKinematics": "inverse kinematics",
    "getCameraImage": "camera",
}
_PARTS_ORDER = ("physics steps", "inverse kinematics", "camera", "other PyBullet calls", "Python around them")


class _CallTimer:
    """Every PyBullet function of ``clients`` timed while installed: each client's functions
    replaced, on the instance, by wrappers that add their call's time and count to
    :attr:`seconds` and :attr:`calls` under its part (:data:`_PARTS`; any other function is
    ``other PyBullet calls``). ``uninstall`` puts the plain functions back; the calls and
    their results are the same either way."""

    def __init__(self, clients):
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._clients = list(clients)
        # PyBullet's functions (not its constants, nor its exception class ``error``)
        names = [n for n in dir(pybullet) if not n.startswith("_") and inspect.isbuiltin(getattr(pybullet, n))]
        for client in self._clients:
            for name in names:
                if name == "disconnect":
                    continue
                plain = bullet_client.BulletClient.__getattr__(client, name)
                part = _PARTS.get(name, "other PyBullet calls")
                client.__dict__[name] = self._timed(plain, part)
        self._names = names

    def _timed(self, fn, part):
        seconds, calls, clock = self.seconds, self.calls, time.perf_counter

        def timed(*args, **kwargs):
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[part] = seconds.get(part, 0.0) + clock() - t0
                calls[part] = calls.get(part, 0) + 1

        return timed

    def take(self) -> tuple[dict[str, float], dict[str, int]]:
        """The times and counts since the last ``take``, and zero them."""
        out = dict(self.seconds), dict(self.calls)
        self.seconds.clear()
        self.calls.clear()
        return out

    def uninstall(self) -> None:
        for client in self._clients:
            for name in self._names:
                client.__dict__.pop(name, None)


def profile_env(repeats: int = 30) -> dict[str, dict[str, float]]:
    """Where reset, push and grasp spend their time: for each, its median milliseconds
    (``ms``) and the share of its total time (over ``repeats`` of it, the scenes of
    :func:`bench_env`) in PyBullet's simulation steps, its inverse kinematics, the camera,
    its other calls, and the Python around them (the rest), with the steps' and IK solves'
    counts per call (``steps``, ``ik_solves``). The floor (:func:`_floor_s`) is, by
    definition, all steps and one capture."""
    env = PushGraspEnv()
    world = env.world
    timer = _CallTimer([world.pb, world.scene_pb])
    world.robot._step = world.pb.stepSimulation  # the arm's steps through the timed function
    rng = np.random.default_rng(0)
    runs: dict[str, list[tuple[float, dict, dict]]] = {"reset": [], "push": [], "grasp": []}

    def timed(name, fn):
        timer.take()
        t0 = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t0
        runs[name].append((wall, *timer.take()))
        return out

    try:
        for i in range(repeats):
            seed = 10_000 + i
            timed("reset", lambda seed=seed: env.reset(seed=seed))
            point = rng.uniform(-1, 1, size=3).astype(np.float32)
            _, _, terminated, _, _ = timed("push", lambda point=point: env.step({"primitive": 0, "point": point}))
            if not terminated:
                timed("grasp", lambda: env.step({"primitive": 1, "point": np.zeros(3, np.float32)}))
    finally:
        timer.uninstall()
        env.close()
    out: dict[str, dict[str, float]] = {}
    for name, rows in runs.items():
        if not rows:  # every push of the run ended its episode: no grasp to time
            continue
        total = sum(wall for wall, _, _ in rows)
        parts = {p: sum(s.get(p, 0.0) for _, s, _ in rows) for p in _PARTS_ORDER[:-1]}
        parts["Python around them"] = total - sum(parts.values())
        out[name] = {
            "ms": _median_ms([wall for wall, _, _ in rows]),
            **{f"{p} share": v / total for p, v in parts.items()},
            "steps": sum(c.get("physics steps", 0) for _, _, c in rows) / len(rows),
            "ik_solves": sum(c.get("inverse kinematics", 0) for _, _, c in rows) / len(rows),
        }
    return out
