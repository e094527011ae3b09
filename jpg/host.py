"""The env side of the SAC training loop (:mod:`jpg.rollout`): :class:`PushHost`, which
``io_callback`` calls once per tick, and what crosses the callback (the tick's *mode*,
:class:`EpisodeStats` sent, :class:`HostReply` returned). Its env thread computes in
numpy and PyBullet, no JAX. :mod:`jpg.rollout` re-exports PushHost, EpisodeStats and the modes.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

PUSH, END, SKIP, START = 0, 1, 2, 3  # what a tick asks of the host (jpg.rollout's module docstring)


# ------------------------------------------------------------------ what crosses the callback
class EpisodeStats(NamedTuple):
    """The jitted side's running figures of the episode, sent to the host every tick."""

    ret: jax.Array
    p_start: jax.Array
    p_now: jax.Array
    pushes: jax.Array
    env_steps: jax.Array
    alpha: jax.Array


class HostReply(NamedTuple):
    """What the host returns every tick: the observation and what the env said."""

    rgb: jax.Array  # (H, W, 3) uint8
    depth: jax.Array  # (H, W) float32
    mask: jax.Array  # (H, W) uint8
    left_workspace: jax.Array  # bool: the push sent the target out of the workspace
    grasp_success: jax.Array  # bool: the grasp made in this tick (PUSH with grasp_after) succeeded


# ------------------------------------------------------------------ host side
class PushHost:
    """The env side of the loop; called by ``io_callback`` once per tick.

    Owns a :class:`jpg.sim.env.PushGraspEnv` and the scene-seed counter, remembers the
    pushes of the current episode (to rebuild it on resume) and the finished episodes
    (until the Python loop collects them). ``env_seconds`` is the time spent inside the
    env (reset, push, grasp), for the loop-overhead benchmark.
    """

    def __init__(self, env, first_seed: int, max_pushes: int, grasp_reward: float = 0.0):
        self.env = env
        self.next_seed = int(first_seed)
        self.seed: int | None = None
        self.max_pushes = max_pushes
        self.grasp_reward = grasp_reward
        self.actions: list[list[float]] = []
        self.episodes: list[dict] = []
        self.skipped = 0
        self.num_episodes = 0
        self.env_seconds = 0.0
        self._in_ws = True
        self._grasp: bool | None = None  # the outcome of a grasp made right after the last push
        self._thread: ThreadPoolExecutor | None = None  # runs the env for start/finish
        self._pending = None
        cam = env.cfg.camera
        self.shapes = HostReply(
            jax.ShapeDtypeStruct((cam.height, cam.width, 3), jnp.uint8),
            jax.ShapeDtypeStruct((cam.height, cam.width), jnp.float32),
            jax.ShapeDtypeStruct((cam.height, cam.width), jnp.uint8),
            jax.ShapeDtypeStruct((), jnp.bool_),
            jax.ShapeDtypeStruct((), jnp.bool_),
        )

    # --- the callbacks
    def start(self, mode, action, grasp_after, stats: EpisodeStats) -> np.ndarray:
        """Begin this tick's env work (:meth:`__call__`) in the host's env thread and return
        at once, so that the jitted side computes meanwhile; :meth:`finish` collects it."""
        if self._pending is not None:
            raise RuntimeError("PushHost.start called twice without finish")
        if self._thread is None:
            self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="jpg-env")
        args = [np.array(a, copy=True) for a in (mode, action, grasp_after)]  # the callback's buffers are XLA's
        stats = EpisodeStats(*(np.array(v, copy=True) for v in stats))
        self._pending = self._thread.submit(self.__call__, *args, stats)
        return np.int32(0)

    def finish(self, ready, _after) -> HostReply:
        """Wait for the env work begun by :meth:`start` and return its reply. ``ready`` is
        start's result and ``_after`` anything computed meanwhile: they order the calls."""
        pending, self._pending = self._pending, None
        if pending is None:
            raise RuntimeError("PushHost.finish called without start")
        return pending.result()

    def __call__(self, mode, action, grasp_after, stats: EpisodeStats) -> HostReply:
        """PUSH: push at ``action`` (in the env's frame), then grasp at once if ``grasp_after``
        and the target is still in the workspace. END: finish the episode (grasp unless
        done) and reset; SKIP/START: reset."""
        mode = int(mode)
        left, success = False, False
        t0 = time.perf_counter()
        if mode == PUSH:
            point = np.asarray(action, np.float32)
            obs, _, _, _, info = self.env.step({"primitive": 0, "point": point})
            if info.get("push_refused"):
                raise RuntimeError("the rollout asked for more pushes than the env allows (max_pushes)")
            self.actions.append(point.tolist())
            self._in_ws = bool(info["target_in_workspace"])
            left = not self._in_ws
            if bool(grasp_after) and self._in_ws:
                success = self._grasp = self._do_grasp()
        else:
            if mode == END:
                self._finish(stats)
            elif mode == SKIP:
                self.skipped += 1
            obs = self._reset()
        self.env_seconds += time.perf_counter() - t0
        return HostReply(obs["rgb"], obs["depth"], obs["mask"], np.bool_(left), np.bool_(success))

    def _do_grasp(self) -> bool:
        _, _, _, _, info = self.env.step({"primitive": 1, "point": np.zeros(3, np.float32)})
        return bool(info["grasp_success"])

    def _reset(self):
        self.seed = self.next_seed
        self.next_seed += 1
        self.actions = []
        self._in_ws = True
        self._grasp = None
        obs, _ = self.env.reset(seed=self.seed)
        return obs

    def _finish(self, stats: EpisodeStats) -> None:
        """Grasp (unless the target left or the grasp was made already) and record the episode."""
        grasped = self._in_ws
        success = self._grasp if self._grasp is not None else (self._do_grasp() if grasped else False)
        ret = float(stats.ret)  # the grasp bonus of the latent reward is in it already
        self.episodes.append(
            {
                "episode": self.num_episodes,
                "seed": self.seed,
                "return": ret,
                "p_before": float(stats.p_start),
                "p_after": float(stats.p_now),
                "pushes": int(stats.pushes),
                "grasped": grasped,
                "grasp_success": success,
                "out_of_workspace": not self._in_ws,
                "env_steps": int(stats.env_steps),
                "alpha": float(stats.alpha),
            }
        )
        self.num_episodes += 1

    # --- resume
    def state(self) -> dict:
        return {
            "next_seed": self.next_seed,
            "seed": self.seed,
            "actions": [list(a) for a in self.actions],
            "grasp": self._grasp,
            "skipped": self.skipped,
            "num_episodes": self.num_episodes,
        }

    def restore(self, s: dict) -> None:
        """Rebuild the env as it was when ``state()`` was taken (reset + replay the pushes)."""
        self.skipped, self.num_episodes = int(s["skipped"]), int(s["num_episodes"])
        self.seed, self.actions = s["seed"], []
        if self.seed is not None:
            self.env.reset(seed=int(self.seed))
            self._in_ws = True
            for a in s["actions"]:
                _, _, _, _, info = self.env.step({"primitive": 0, "point": np.asarray(a, np.float32)})
                self.actions.append(list(a))
                self._in_ws = bool(info["target_in_workspace"])
        self._grasp = s["grasp"]  # made already: its outcome is all the episode still needs
        self.next_seed = int(s["next_seed"])
