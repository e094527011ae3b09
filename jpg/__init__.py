"""jpg: pushing to help grasping in clutter, in JAX.

``import jpg`` registers the gymnasium env ``jpg/PushGrasp-v0`` (the paper's scene,
``envs/clutter11.toml``, unless ``scene=`` names another).
"""

import gymnasium

__version__ = "0.1.0"

ENV_ID = "jpg/PushGrasp-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="jpg.sim.env:PushGraspEnv")

__all__ = ["ENV_ID", "__version__"]
