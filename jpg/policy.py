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

:meth:`Policy.best_of` acts on the critic instead: it scores ``n`` actions sampled from
the actor's distribution (and its mean) by the smaller of the two Q-values and pushes at
the best (the ``ours_critic`` method of :mod:`jpg.evaluate`); :meth:`Policy.judge` scores
the mean action beside points given in the env's frame (``ours_or_heuristic``).

:func:`save` writes the inference parameters (the actor, and the critic when given) with
the settings above in the checkpoint's metadata; :func:`load` rebuilds the policy from
them, without the training state or the replay buffer (:func:`pusher`: a trained run's
policy as ``obs -> point``); :func:`load_critic` reads the
critic, from the policy checkpoint or, for runs saved before it held one, from the SAC
training checkpoint.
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

    def point(self, actor):
        """A jitted ``(z, p, mask, key=None) -> point (3,) float32 numpy``: the mean action, or
        with ``key`` an action sampled from the policy's squashed Gaussian."""
        fn = jax.jit(lambda actor, z, p, mask, key: self.act(actor, z, p, self.frame(mask), key)[1])
        return _on_numpy(fn, actor)

    def greedy(self, actor):
        """A jitted ``(z, p, mask) -> point (3,) float32 numpy`` of the mean action (evaluation)."""
        act = self.point(actor)
        return lambda z, p, mask: act(z, p, mask)

    def best_of(self, actor, critic, n: int = 64):
        """A jitted ``(z, p, mask, key) -> point (3,) float32 numpy``: of ``n`` actions sampled
        from the actor at this observation, and the mean action, the one with the highest
        ``min(Q1, Q2)`` (ties to the first: the mean)."""
        if n < 1:
            raise ValueError(f"best_of needs n >= 1 candidates, got {n}")

        def choose(actor, critic, z, p, mask, key):
            obs = self.features(z, p)
            cand = self._candidates(actor, obs, key, n)
            return self.to_world(cand[jnp.argmax(self._min_q(critic, obs, cand))], self.frame(mask))

        return _on_numpy(jax.jit(choose), actor, critic)

    def from_world(self, a_world: jax.Array, theta: jax.Array) -> jax.Array:
        """A point in the env's box coordinates (..., 3) to the policy's frame: the inverse of
        :meth:`to_world`, clipped into the policy's [-1, 1]^3 (:func:`jpg.view.world_to_aligned`)."""
        return view.world_to_aligned(a_world, theta)

    def _min_q(self, critic, obs: jax.Array, cand: jax.Array) -> jax.Array:
        """``min(Q1, Q2)`` (n,) of the actions ``cand`` (n, 3) at the observation ``obs``."""
        q = self.agent.critic_net.apply({"params": critic}, jnp.broadcast_to(obs, (len(cand), obs.shape[0])), cand)
        return q.min(axis=0)

    def judge(self, actor, critic):
        """A jitted ``(z, p, mask, points (k, 3)) -> q (k + 1,) float32 numpy``: ``min(Q1, Q2)``
        at this observation of the mean action and of ``points`` (given in the env's frame,
        each taken to the policy's by :meth:`from_world`). The ``ours_or_heuristic`` method
        of :mod:`jpg.evaluate` pushes at the higher of the mean action and the height
        heuristic's point. A point outside the turned box is judged at its clipped image,
        the nearest point the policy could have chosen; the env still gets the point itself."""

        def run(actor, critic, z, p, mask, points):
            obs = self.features(z, p)
            mean = self.agent.act(actor, obs, None)
            cand = jnp.concatenate([mean[None], self.from_world(points, self.frame(mask))])
            return self._min_q(critic, obs, cand)

        fn = jax.jit(run)

        def q(z, p, mask, points):
            pts = jnp.asarray(points, jnp.float32).reshape(-1, ACTION_DIM)
            return np.asarray(fn(actor, critic, jnp.asarray(z, jnp.float32), jnp.float32(p), mask, pts), np.float32)

        return q

    def _candidates(self, actor, obs, key, n: int) -> jax.Array:
        """(n + 1, 3) actions in the policy's frame: the mean one, then ``n`` sampled from the
        policy's squashed Gaussian at ``obs`` with ``key``."""
        mean, log_std = self.agent.dist(actor, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, (n, ACTION_DIM))
        return jnp.concatenate([jnp.tanh(mean)[None], jnp.tanh(u)])

    def candidates(self, actor, n: int = 64):
        """A jitted ``(z, p, mask, key) -> points (n + 1, 3) float32 numpy`` in the env's
        frame: the mean action first, then ``n`` samples (what ``ours_contact`` picks from)."""
        if n < 1:
            raise ValueError(f"candidates needs n >= 1 samples, got {n}")
        fn = jax.jit(
            lambda actor, z, p, mask, key: self.to_world(
                self._candidates(actor, self.features(z, p), key, n), self.frame(mask)
            )
        )
        return _on_numpy(fn, actor)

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


def _on_numpy(fn, *params):
    """``fn(*params, z, p, mask, key)`` (jitted) as ``(z, p, mask, key=None) -> float32 numpy``:
    the latent and P given as arrays or floats, the result brought back to the host."""

    def act(z, p, mask, key=None):
        return np.asarray(fn(*params, jnp.asarray(z, jnp.float32), jnp.float32(p), mask, key), np.float32)

    return act


def pusher(workdir: str | Path, run: str = "ours"):
    """``obs -> push point`` (3,) float32 in the env's box coordinates: the mean action of the
    trained policy ``run`` of a ``python -m jpg.train`` workdir, seeing that run's own
    autoencoder and GSP (P of a view without target pixels is 0), as :mod:`jpg.evaluate`'s
    ``ours`` pushes. The collect stage's second round (``collect.policy_run``) uses it."""
    wd = Workdir(workdir)
    predictor = load_gsp(wd.root)
    policy, actor = load(wd.sac(run).policy)
    greedy = policy.greedy(actor)

    def push(obs: dict) -> np.ndarray:
        z, p = predictor.encode_predict(obs["rgb"], obs["depth"], obs["mask"])
        return greedy(z, p, obs["mask"])

    return push


def from_settings(s: dict, source: str | None = None) -> Policy:
    agent_cfg = from_dict(SACConfig, s["agent"], source=source)
    return Policy.create(agent_cfg, s["uses_p"], s["action_frame"], s["aligned"], s["latent_mean"], s["latent_std"])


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


def load(directory: str | Path) -> tuple[Policy, dict]:
    """``(policy, actor_params)`` of the latest checkpoint in ``directory`` (:func:`save`)."""
    policy, params = _restore(directory)
    return policy, params["actor"]


def _critic_template(policy: Policy):
    a = policy.agent
    obs, act = jnp.zeros((1, a.obs_dim)), jnp.zeros((1, ACTION_DIM))
    return ckpt.shape_template(a.critic_net.init, jax.random.PRNGKey(0), obs, act)["params"]


def load_critic(directory: str | Path):
    """The critic's parameters of the policy saved in ``directory`` (see :func:`attach_critic`
    for a policy saved with its actor only)."""
    _, params = _restore(directory)
    if "critic" not in params:
        raise ckpt.CheckpointError(
            f"the policy in {directory} holds its actor only; jpg.policy.attach_critic(policy_dir, "
            "sac_training_ckpt) copies the critic into it from the SAC run's training checkpoint"
        )
    return params["critic"]


def attach_critic(directory: str | Path, training_ckpt: str | Path) -> bool:
    """Give a policy saved with its actor only (before critics were kept) the critic of the
    SAC run's last training checkpoint (``carry.sac.critic``), checked against the policy's
    network shapes, and the actor that checkpoint holds checked equal to the saved one.
    Returns False when the policy already holds a critic."""
    meta = ckpt.metadata(directory)
    if meta["user"].get("has_critic"):
        return False
    policy, actor = load(directory)
    if ckpt.latest_step(training_ckpt) is None:
        raise FileNotFoundError(f"no SAC training checkpoint in {training_ckpt} to read the critic of {directory}")
    try:
        sac_state = ckpt.restore(training_ckpt)["carry"]["sac"]
        trained_actor, critic = sac_state["actor"], sac_state["critic"]
    except (KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"checkpoint {training_ckpt}: no carry/sac/critic in it ({e!r})") from None
    trained_actor = ckpt.fill(actor, trained_actor, training_ckpt)
    same = jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), actor, trained_actor))
    if not same:
        raise ckpt.CheckpointError(
            f"the last training checkpoint {training_ckpt} holds another actor than the policy in {directory}"
        )
    critic = ckpt.fill(_critic_template(policy), critic, training_ckpt)
    extra = {k: v for k, v in meta["user"].items() if k not in ("policy", "has_critic")}
    # the next step, so the actor-only checkpoint stays whole until the new one is in place
    save(directory, policy, actor, meta["step"] + 1, extra, critic=critic)
    return True
