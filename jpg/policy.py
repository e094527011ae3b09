"""The push policy's inference: what it sees, how it acts, and loading a trained one.

The SAC step loop (:mod:`jpg.rollout`) and the evaluation (:mod:`jpg.evaluate`) both act
through a :class:`Policy`:

* :meth:`Policy.features` ``(z, p) -> obs``: the latent standardised with the training
  split's statistics, with P appended for the GSP-rewarded agent (``ours``);
* :meth:`Policy.act` ``(actor, z, p, theta, key=None) -> (a, a_world)``: the action in the
  policy's frame (a sample, or the mean ``tanh(mu)`` without a key) and the same point in
  the env's box coordinates. With the ``target`` action frame and an aligned autoencoder,
  the policy's frame is the aligned view's, turned by ``theta`` (:meth:`Policy.frame` of
  the observation's mask), so what the policy sees and where it pushes agree.

:func:`save` writes the inference parameters (the actor only) with the settings above in
the checkpoint's metadata; :func:`load` rebuilds the policy from them, without the
training state or the replay buffer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jpg import ckpt, view
from jpg.config import from_dict, to_dict
from jpg.sac import SAC, SACConfig

ACTION_DIM = 3  # a point in the push box, in [-1, 1]^3


@dataclass(frozen=True, eq=False)
class Policy:
    """A push policy's fixed settings; the actor's parameters are passed to each call."""

    agent: SAC
    uses_p: bool  # the observation ends with P (ours); the sac_no_gsp baseline sees the latent only
    action_frame: str  # "target" (the aligned view's frame) or "world" (the env's box axes)
    aligned: bool  # the autoencoder aligns its view to the target
    z_mean: np.ndarray
    z_std: np.ndarray

    @classmethod
    def create(cls, agent_cfg: SACConfig, uses_p: bool, action_frame: str, aligned: bool, z_mean, z_std) -> Policy:
        z_mean = np.asarray(z_mean, np.float32)
        z_std = np.asarray(z_std, np.float32)
        agent = SAC(agent_cfg, len(z_mean) + (1 if uses_p else 0), ACTION_DIM)
        return cls(agent, uses_p, action_frame, aligned, z_mean, z_std)

    @property
    def latent_dim(self) -> int:
        return len(self.z_mean)

    def features(self, z: jax.Array, p: jax.Array) -> jax.Array:
        """The policy's observation from one latent ``z`` (latent_dim,) and P (scalar)."""
        zn = (z - self.z_mean) / self.z_std
        return jnp.concatenate([zn, jnp.asarray(p, jnp.float32)[None]]) if self.uses_p else zn

    def frame(self, mask: jax.Array) -> jax.Array:
        """The angle that turns the policy's frame into the world's, for a mask (H, W)."""
        if self.action_frame == "world" or not self.aligned:
            return jnp.zeros((), jnp.float32)
        return view.mask_frame(mask)[2]

    def to_world(self, a: jax.Array, theta: jax.Array) -> jax.Array:
        """A point in the policy's frame to the env's box coordinates."""
        return view.aligned_to_world(a, theta)

    def act(self, actor, z, p, theta, key: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """``(a, a_world)``: a sampled action (``key`` given) or the mean one, in the policy's
        frame and in the env's."""
        a = self.agent.act(actor, self.features(z, p), key)
        return a, self.to_world(a, theta)

    def greedy(self, actor):
        """A jitted ``(z, p, mask) -> point (3,) float32 numpy`` of the mean action (evaluation)."""
        fn = jax.jit(lambda actor, z, p, mask: self.act(actor, z, p, self.frame(mask))[1])
        return lambda z, p, mask: np.asarray(fn(actor, jnp.asarray(z, jnp.float32), jnp.float32(p), mask), np.float32)

    def settings(self) -> dict:
        """What :func:`load` needs to rebuild the policy (JSON)."""
        return {
            "agent": to_dict(self.agent.cfg),
            "uses_p": self.uses_p,
            "action_frame": self.action_frame,
            "aligned": self.aligned,
            "latent_mean": self.z_mean.tolist(),
            "latent_std": self.z_std.tolist(),
        }


def from_settings(s: dict, source: str | None = None) -> Policy:
    agent_cfg = from_dict(SACConfig, s["agent"], source=source)
    return Policy.create(agent_cfg, s["uses_p"], s["action_frame"], s["aligned"], s["latent_mean"], s["latent_std"])


def save(directory: str | Path, policy: Policy, actor, step: int, extra: dict | None = None) -> Path:
    """Write the actor's parameters and the policy's settings as checkpoint ``step``."""
    meta = {"policy": policy.settings(), **(extra or {})}
    return ckpt.save(directory, step, {"actor": jax.device_get(actor)}, meta, keep=1)


def load(directory: str | Path) -> tuple[Policy, dict]:
    """``(policy, actor_params)`` of the latest checkpoint in ``directory`` (:func:`save`)."""
    settings = ckpt.metadata(directory)["user"]["policy"]
    policy = from_settings(settings, source=str(directory))
    template = policy.agent.actor_net.init(jax.random.PRNGKey(0), jnp.zeros((1, policy.agent.obs_dim)))["params"]
    actor = ckpt.restore(directory, template={"actor": template})["actor"]
    return policy, actor
