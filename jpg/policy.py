"""The push policy's inference: what it sees, how it acts, and loading a trained one.

The SAC step loop (:mod:`jpg.rollout`) and the evaluation (:mod:`jpg.eval`) both act
through a :class:`Policy`:

* :meth:`Policy.features` ``(z, p, h=None) -> obs``: the latent standardised with the
  training split's statistics, with P appended for the GSP-rewarded agent (``ours``), and
  then ``h`` (:meth:`Policy.image_features` of the depth image and mask) for a policy that
  also sees the push box's heights or the target's place in the view (``[sac] heights``,
  ``position``; off by default);
* :meth:`Policy.act` ``(actor, z, p, theta, key=None, h=None) -> (a, a_world)``: the action in the
  policy's frame (a sample, or the mean ``tanh(mu)`` without a key) and the same point in
  the env's box coordinates. With the ``target`` action frame and an aligned autoencoder,
  the policy's frame is the aligned view's, turned by ``theta`` (:meth:`Policy.frame` of
  the observation's mask), so what the policy sees and where it pushes agree.

:func:`save` writes the inference parameters (the actor, and the critic when given) with
the settings above in the checkpoint's metadata; :func:`load` rebuilds the policy from
them, without the training state or the replay buffer (:func:`pusher`: a trained run's
policy as ``obs -> point``); :func:`load_critic` reads the critic. Without a folder, both
load the policy shipped in the package (``jpg/weights/policy/ours``, :data:`SHIPPED`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jpg import ckpt, view
from jpg.config import ConfigError, from_dict, to_dict
from jpg.predictor import load_gsp
from jpg.sac import SAC, SACConfig
from jpg.workdir import Workdir

ACTION_DIM = 3  # a point in the push box, in [-1, 1]^3
SHIPPED = Path(__file__).resolve().parent / "weights" / "policy" / "ours"  # jpg.weights.POLICY


@dataclass(frozen=True, eq=False)
class Policy:
    """A push policy's fixed settings; the actor's parameters are passed to each call."""

    agent: SAC
    uses_p: bool  # the observation ends with P (ours); the sac_no_gsp baseline sees the latent only
    action_frame: str  # "target" (the aligned view's frame) or "world" (the env's box axes)
    aligned: bool  # the autoencoder aligns its view to the target
    z_mean: np.ndarray
    z_std: np.ndarray
    heights: Heights | None = None  # also the heights in the push box (None: the latent and P alone)
    position: bool = False  # also where the target is in the view (the workspace)

    @classmethod
    def create(
        cls,
        agent_cfg: SACConfig,
        uses_p: bool,
        action_frame: str,
        aligned: bool,
        z_mean,
        z_std,
        heights=None,
        position: bool = False,
    ) -> Policy:
        z_mean = np.asarray(z_mean, np.float32)
        z_std = np.asarray(z_std, np.float32)
        extra = _image_dim(heights, position)
        agent = SAC(agent_cfg, len(z_mean) + (1 if uses_p else 0) + extra, ACTION_DIM)
        return cls(agent, uses_p, action_frame, aligned, z_mean, z_std, heights, bool(position))

    @property
    def latent_dim(self) -> int:
        return len(self.z_mean)

    @property
    def image_dim(self) -> int:
        """The length of :meth:`image_features`' vector (0 for a policy that sees the latent alone)."""
        return _image_dim(self.heights, self.position)

    def image_features(self, depth: jax.Array | None, mask: jax.Array) -> jax.Array:
        """What the policy sees of the observation besides the latent (and P), from its depth
        image and mask (H, W): the push box's heights (:func:`jpg.view.height_grid`) in the
        policy's frame over the box's height, flattened, when it sees them; then, when it sees
        the position, where the target is in the view (:func:`jpg.view.view_position`) in the
        policy's frame; an empty vector when it sees neither."""
        parts = []
        theta = self.frame(mask)
        if self.heights is not None:
            hs = self.heights
            grid = view.height_grid(jnp.asarray(depth, jnp.float32), mask, theta, hs.grid, hs.half_px, hs.eye_m)
            parts.append((grid / hs.scale_m).reshape(-1))
        if self.position:
            parts.append(view.view_position(mask, theta))
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), jnp.float32)

    def features(self, z: jax.Array, p: jax.Array, h: jax.Array | None = None) -> jax.Array:
        """The policy's observation from one latent ``z`` (latent_dim,) and P (scalar), and
        ``h`` (:meth:`image_features`) for a policy that sees more of the image."""
        zn = (z - self.z_mean) / self.z_std
        parts = [zn, jnp.asarray(p, jnp.float32)[None]] if self.uses_p else [zn]
        if self.image_dim:
            if h is None:
                raise ValueError("this policy also sees the depth image or the mask: give h (Policy.image_features)")
            parts.append(jnp.asarray(h, jnp.float32))
        return jnp.concatenate(parts) if len(parts) > 1 else zn

    def frame(self, mask: jax.Array) -> jax.Array:
        """The angle that turns the policy's frame into the world's, for a mask (H, W)."""
        if self.action_frame == "world" or not self.aligned:
            return jnp.zeros((), jnp.float32)
        return view.mask_frame(mask)[2]

    def to_world(self, a: jax.Array, theta: jax.Array) -> jax.Array:
        """A point in the policy's frame to the env's box coordinates."""
        return view.aligned_to_world(a, theta)

    def act(self, actor, z, p, theta, key: jax.Array | None = None, h=None) -> tuple[jax.Array, jax.Array]:
        """``(a, a_world)``: a sampled action (``key`` given) or the mean one, in the policy's
        frame and in the env's (``h``: :meth:`image_features`, for a policy that sees more than
        z and P)."""
        a = self.agent.act(actor, self.features(z, p, h), key)
        return a, self.to_world(a, theta)

    def point(self, actor):
        """A jitted ``(z, p, mask, key=None, depth=None) -> point (3,) float32 numpy``: the mean
        action, or with ``key`` an action sampled from the policy's squashed Gaussian. ``depth``
        (the observation's depth image) is needed by a policy that sees the heights."""

        def point(actor, z, p, mask, key, depth):
            h = self.image_features(depth, mask) if self.image_dim else None
            return self.act(actor, z, p, self.frame(mask), key, h)[1]

        fn = jax.jit(point)
        needs_depth = self.heights is not None  # the position is read off the mask
        return _on_numpy(fn, needs_depth, actor)

    def greedy(self, actor):
        """A jitted ``(z, p, mask, depth=None) -> point (3,) float32 numpy`` of the mean action
        (evaluation)."""
        act = self.point(actor)
        return lambda z, p, mask, depth=None: act(z, p, mask, depth=depth)

    def from_world(self, a_world: jax.Array, theta: jax.Array) -> jax.Array:
        """A point in the env's box coordinates (..., 3) to the policy's frame: the inverse of
        :meth:`to_world`, clipped into the policy's [-1, 1]^3 (:func:`jpg.view.world_to_aligned`)."""
        return view.world_to_aligned(a_world, theta)

    def settings(self) -> dict:
        """What :func:`load` needs to rebuild the policy (JSON)."""
        return {
            "agent": to_dict(self.agent.cfg),
            "uses_p": self.uses_p,
            "action_frame": self.action_frame,
            "aligned": self.aligned,
            "latent_mean": self.z_mean.tolist(),
            "latent_std": self.z_std.tolist(),
            **({} if self.heights is None else {"heights": self.heights.settings()}),
            **({"position": True} if self.position else {}),
        }


@dataclass(frozen=True)
class Heights:
    """How a policy reads the push box's heights off the depth image (:func:`jpg.view.height_grid`):
    a ``grid`` x ``grid`` array, the box's half sides ``half_px`` (x, y) in pixels, the camera's
    height ``eye_m`` and the box's height ``scale_m`` (the unit of what the policy sees)."""

    grid: int
    half_px: tuple[float, float]
    eye_m: float
    scale_m: float

    def __post_init__(self):  # hashable (the compiled chunk's key) whatever it was given
        object.__setattr__(self, "half_px", tuple(float(v) for v in self.half_px))

    @classmethod
    def of_scene(cls, grid: int, scene) -> Heights:
        """The heights of a scene's camera and push box (a floor pixel's size at the floor)."""
        cam, box = scene.camera, scene.push.box_m
        per_m = cam.height / cam.view_m
        return cls(int(grid), (box[0] / 2 * per_m, box[1] / 2 * per_m), float(cam.eye_height_m), float(box[2]))

    def settings(self) -> dict:
        return {"grid": self.grid, "half_px": list(self.half_px), "eye_m": self.eye_m, "scale_m": self.scale_m}


def _image_dim(heights: Heights | None, position: bool) -> int:
    """How many numbers a policy sees besides z and P (:meth:`Policy.image_features`)."""
    return (0 if heights is None else heights.grid**2) + (2 if position else 0)


def _on_numpy(fn, needs_depth: bool, *params):
    """``fn(*params, z, p, mask, key, depth)`` (jitted) as ``(z, p, mask, key=None, depth=None)
    -> float32 numpy``: the latent and P given as arrays or floats, the result brought back to
    the host; ``depth`` is passed on only where the policy reads it."""

    def act(z, p, mask, key=None, depth=None):
        if needs_depth and depth is None:
            raise ValueError("this policy also sees the push box's heights: give the observation's depth")
        d = jnp.asarray(depth, jnp.float32) if needs_depth else None
        return np.asarray(fn(*params, jnp.asarray(z, jnp.float32), jnp.float32(p), mask, key, d), np.float32)

    return act


def pusher(workdir: str | Path | None = None, run: str = "ours"):
    """``obs -> push point`` (3,) float32 in the env's box coordinates: the mean action of the
    trained policy ``run`` of a ``python -m jpg.train`` workdir, seeing that run's own
    autoencoder and GSP (P of a view without target pixels is 0), as the evaluation's
    ``ours`` pushes; without a workdir, the shipped policy with the shipped encoder and GSP.
    The collect stage's second round (``collect.policy_run``) uses it."""
    if workdir is None:
        if run != "ours":
            raise ValueError(f"the shipped weights hold the policy 'ours' only, not {run!r}; give a workdir")
        predictor, (policy, actor) = load_gsp(), load()
    else:
        wd = Workdir(workdir)
        predictor = load_gsp(wd.root)
        policy, actor = load(wd.sac(run).policy)
    greedy = policy.greedy(actor)

    def push(obs: dict) -> np.ndarray:
        z, p = predictor.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        return greedy(z, p, obs["mask"], obs["depth"])

    return push


def from_settings(s: dict, source: str | None = None) -> Policy:
    agent_cfg = from_dict(SACConfig, s["agent"], source=source)
    hs = s.get("heights")
    heights = None if hs is None else Heights(hs["grid"], hs["half_px"], hs["eye_m"], hs["scale_m"])
    return Policy.create(
        agent_cfg,
        s["uses_p"],
        s["action_frame"],
        s["aligned"],
        s["latent_mean"],
        s["latent_std"],
        heights,
        s.get("position", False),
    )


def save(directory: str | Path, policy: Policy, actor, step: int, extra: dict | None = None, critic=None) -> Path:
    """Write the actor's parameters (and the critic's, when given) and the policy's settings
    as checkpoint ``step``."""
    meta = {"policy": policy.settings(), "has_critic": critic is not None, **(extra or {})}
    tree = {"actor": jax.device_get(actor)}
    if critic is not None:
        tree["critic"] = jax.device_get(critic)
    return ckpt.save(directory, step, tree, meta, keep=1)


def _check_meta(meta: dict, folder) -> None:
    """Every field of a policy checkpoint's metadata that loading uses, before it is used."""
    s = meta.get("policy")
    ckpt.require(type(s) is dict, folder, "policy", "the policy's settings (an object)", s)
    ckpt.require(type(s.get("agent")) is dict, folder, "policy.agent", "the SAC settings (an object)", s.get("agent"))
    for key in ("uses_p", "aligned"):
        ckpt.require(type(s.get(key)) is bool, folder, f"policy.{key}", "true or false", s.get(key))
    frame = s.get("action_frame")
    ckpt.require(frame in ("target", "world"), folder, "policy.action_frame", "'target' or 'world'", frame)
    mean, std = s.get("latent_mean"), s.get("latent_std")
    ckpt.require(ckpt.is_numbers(mean, None, most=4096) and mean, folder, "policy.latent_mean", "numbers", mean)
    ckpt.require(
        ckpt.is_numbers(std, len(mean), 1e-12), folder, "policy.latent_std", f"{len(mean)} positive numbers", std
    )
    hs = s.get("heights")
    if hs is not None:
        ckpt.require(type(hs) is dict, folder, "policy.heights", "an object", hs)
        ok = type(hs.get("grid")) is int and 1 <= hs["grid"] <= 32
        ckpt.require(ok, folder, "policy.heights.grid", "an integer in [1, 32]", hs.get("grid"))
        half = hs.get("half_px")
        ckpt.require(ckpt.is_numbers(half, 2, 1e-6), folder, "policy.heights.half_px", "2 positive numbers", half)
        for key in ("eye_m", "scale_m"):
            v = hs.get(key)
            ckpt.require(ckpt.is_numbers([v], 1, 1e-6), folder, f"policy.heights.{key}", "a positive number", v)
    pos = s.get("position", False)
    ckpt.require(type(pos) is bool, folder, "policy.position", "true or false", pos)
    has = meta.get("has_critic", False)
    ckpt.require(type(has) is bool, folder, "has_critic", "true or false", has)


def _restore(directory: str | Path) -> tuple[Policy, dict]:
    """``(policy, {"actor": ..., ["critic": ...]})`` of the latest checkpoint in ``directory``."""
    meta = ckpt.metadata(directory)["user"]
    _check_meta(meta, directory)
    try:
        policy = from_settings(meta["policy"], source=str(directory))
    except ConfigError as e:
        raise ckpt.CheckpointError(f"checkpoint {directory}: metadata field 'policy': {e}") from None
    agent = policy.agent
    obs = jnp.zeros((1, agent.obs_dim))
    template = {"actor": ckpt.shape_template(agent.actor_net.init, jax.random.PRNGKey(0), obs)["params"]}
    if meta.get("has_critic"):
        template["critic"] = _critic_template(policy)
    return policy, ckpt.restore(directory, template=template)


def load(directory: str | Path | None = None) -> tuple[Policy, dict]:
    """``(policy, actor_params)`` of the latest checkpoint in ``directory`` (:func:`save`);
    without one, the policy shipped in the package (:data:`SHIPPED`, its card
    ``jpg/weights/CARD.md``). It sees the latent of the encoder it was trained with: the
    shipped policy goes with ``jpg.load_gsp()``, a run's with ``jpg.load_gsp(run)``."""
    policy, params = _restore(SHIPPED if directory is None else directory)
    return policy, params["actor"]


def _critic_template(policy: Policy):
    a = policy.agent
    obs, act = jnp.zeros((1, a.obs_dim)), jnp.zeros((1, ACTION_DIM))
    return ckpt.shape_template(a.critic_net.init, jax.random.PRNGKey(0), obs, act)["params"]


def load_critic(directory: str | Path | None = None):
    """The critic's parameters of the policy saved in ``directory`` (default: the shipped one)."""
    directory = SHIPPED if directory is None else directory
    _, params = _restore(directory)
    if "critic" not in params:
        raise ckpt.CheckpointError(
            f"the policy in {directory} holds its actor only (saved before policies kept their critic); "
            "its SAC run's training checkpoint (ckpt/sac/<run>) holds the critic as carry/sac/critic"
        )
    return params["critic"]
