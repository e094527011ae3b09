"""The simulator: the only part of jpg that imports PyBullet.

``World`` is the PyBullet scene (tray, KUKA, camera, blocks, push and grasp);
``PushGraspEnv`` is the gymnasium env registered as ``jpg/PushGrasp-v0``. The scene's
configuration (:mod:`jpg.sim.config`) imports no PyBullet: ``PushGraspEnv`` loads it on
first use.
"""

from jpg.sim.config import SceneConfig, load_scene


def __getattr__(name):
    if name == "PushGraspEnv":
        from jpg.sim.env import PushGraspEnv

        return PushGraspEnv
    raise AttributeError(f"module 'jpg.sim' has no attribute {name!r}")


__all__ = ["PushGraspEnv", "SceneConfig", "load_scene"]
