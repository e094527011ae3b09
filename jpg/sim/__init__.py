"""The simulator: the only part of jpg that imports PyBullet.

``World`` is the PyBullet scene (tray, KUKA, camera, blocks, push and grasp);
``PushGraspEnv`` is the gymnasium env registered as ``jpg/PushGrasp-v0``.
"""

from jpg.sim.config import SceneConfig, load_scene
from jpg.sim.env import PushGraspEnv

__all__ = ["PushGraspEnv", "SceneConfig", "load_scene"]
