"""jpg: pushing to help grasping in clutter, in JAX.

``import jpg`` registers the gymnasium env ``jpg/PushGrasp-v0`` (the paper's scene,
``envs/clutter11.toml``, unless ``scene=`` names another).
"""

import gymnasium

__version__ = "0.1.0"

ENV_ID = "jpg/PushGrasp-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="jpg.sim.env:PushGraspEnv")

_LAZY_MODULES = {
    "autoencoder",
    "bench",
    "calibration",
    "ckpt",
    "data",
    "evaluate",
    "executor",
    "gsp",
    "losses",
    "metrics",
    "policy",
    "predictor",
    "recipe",
    "rollout",
    "sac",
    "train",
    "view",
    "workdir",
}


def __getattr__(name):
    # JAX-heavy parts load on first use, so that `import jpg` (and the env) stays light.
    if name == "load_gsp":
        from jpg.predictor import load_gsp

        return load_gsp
    if name in _LAZY_MODULES:
        import importlib

        return importlib.import_module(f"jpg.{name}")
    raise AttributeError(f"module 'jpg' has no attribute {name!r}")


__all__ = ["ENV_ID", "__version__", "load_gsp"]
