"""The simulator: reset, push, grasp, capture and render times, in milliseconds and in floors."""

from __future__ import annotations

import gc
import time

import numpy as np

import jpg
from jpg.bench.common import _median_ms, _rss_mb
from jpg.progress import bar as progress_bar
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
