"""Soft actor-critic, written out in JAX (paper III.D.2; no RL library).

* Actor: an MLP giving the mean and log-std of a Gaussian; the action is
  ``tanh(u)``, ``u ~ N(mean, std)``, so it lies in (-1, 1) (the push box's normalised
  coordinates). Its log-probability carries the change-of-variables term
  ``log pi(a) = log N(u) - sum log(1 - tanh(u)^2)``, computed in the stable form
  ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``.
* Critics: two Q-networks as one ensemble (``nn.vmap`` over the parameters), with
  Polyak-averaged target copies, ``target <- (1 - tau) target + tau online``. Optionally
  REDQ's larger ensemble (``critics``; the TD target the min over a random
  ``critic_subset``, the actor on the mean of all) and LayerNorm in the critics.
* Temperature: learnt, ``log alpha`` descends ``-log alpha (log pi + target_entropy)``;
  the target entropy is ``-action_dim`` unless set.

The defaults are stable-baselines3's (learning rate 3e-4 for all three optimisers,
batch 256, tau 0.005, gamma 0.99, [256, 256] ReLU networks, initial alpha 1, 100
transitions before learning, one update per environment step). One update
(critic, actor against the updated critic, temperature, Polyak targets) is one jitted
function (one actor forward on the batch serves both the actor's and the
temperature's loss); :meth:`SAC.update_many` runs ``K`` of them in a ``lax.scan``.

Everything here is pure: the state is a pytree (:class:`SACState`), randomness comes
from explicit keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from jpg import replay
from jpg.compiled import jit_method
from jpg.configs import SACConfig

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


# ------------------------------------------------------------------ networks
class Actor(nn.Module):
    hidden: tuple[int, ...]
    action_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = obs
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


class QNet(nn.Module):
    hidden: tuple[int, ...]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        for h in self.hidden:
            x = nn.Dense(h)(x)
            x = nn.relu(nn.LayerNorm()(x) if self.layer_norm else x)
        return nn.Dense(1)(x)[..., 0]


class Critic(nn.Module):
    """``n`` Q-networks with stacked parameters, evaluated together: (n, B)."""

    hidden: tuple[int, ...]
    n: int = 2
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            QNet,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.n,
        )
        return ensemble(self.hidden, self.layer_norm)(obs, action)


# ------------------------------------------------------------------ squashed Gaussian
def log1m_tanh_sq(u: jax.Array) -> jax.Array:
    """``log(1 - tanh(u)^2)``, stable for large ``|u|``."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def squashed_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log-density of ``a = tanh(u)`` for the pre-squash sample ``u`` (sum over action dims)."""
    return gaussian_log_prob(u, mean, log_std) - jnp.sum(log1m_tanh_sq(u), axis=-1)


def sample_action(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(action in (-1, 1), its log-probability) by the reparameterisation trick."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), squashed_log_prob(u, mean, log_std)


# ------------------------------------------------------------------ state
class SACState(struct.PyTreeNode):
    step: jax.Array
    actor: Any
    critic: Any
    target: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any


@dataclass(frozen=True)
class SAC:
    """The networks and optimisers of one SAC agent; every method is pure."""

    cfg: SACConfig
    obs_dim: int
    action_dim: int

    @property
    def actor_net(self) -> Actor:
        return Actor(tuple(self.cfg.hidden), self.action_dim)

    @property
    def critic_net(self) -> Critic:
        return Critic(tuple(self.cfg.hidden), self.cfg.critics, self.cfg.layer_norm)

    @property
    def tx(self) -> optax.GradientTransformation:
        return optax.adam(self.cfg.learning_rate)

    @property
    def target_entropy(self) -> float:
        te = self.cfg.target_entropy
        return -float(self.action_dim) if te is None else float(te)

    def init(self, key: jax.Array) -> SACState:
        """A fresh state: the networks' initial parameters, the optimisers' states, alpha.
        Jitted: the same bits as op by op (:meth:`init_eager`), in half the time, compiled
        once for all equal agents (:func:`jpg.compiled.jit_method`)."""
        return jit_method(self, "init_eager")(key)

    def init_eager(self, key: jax.Array) -> SACState:
        """:meth:`init`, op by op."""
        ka, kc = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_dim))
        act = jnp.zeros((1, self.action_dim))
        actor = self.actor_net.init(ka, obs)["params"]
        critic = self.critic_net.init(kc, obs, act)["params"]
        log_alpha = jnp.asarray(math.log(self.cfg.init_alpha), jnp.float32)
        tx = self.tx
        return SACState(
            step=jnp.zeros((), jnp.int32),
            actor=actor,
            critic=critic,
            target=jax.tree_util.tree_map(jnp.copy, critic),
            log_alpha=log_alpha,
            actor_opt=tx.init(actor),
            critic_opt=tx.init(critic),
            alpha_opt=tx.init(log_alpha),
        )

    # ------------------------------------------------------------ acting
    def dist(self, actor_params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.actor_net.apply({"params": actor_params}, obs)

    def act(self, actor_params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """A sampled action (``key`` given) or the deterministic ``tanh(mean)``; obs (..., obs_dim)."""
        mean, log_std = self.dist(actor_params, obs)
        if key is None:
            return jnp.tanh(mean)
        return sample_action(key, mean, log_std)[0]

    # ------------------------------------------------------------ learning
    def update(self, state: SACState, batch: dict, key: jax.Array) -> tuple[SACState, dict]:
        """One SAC update on ``batch`` = {obs, action, reward, next_obs, done}."""
        cfg = self.cfg
        tx = self.tx
        k_next, k_pi = jax.random.split(key)
        obs, action = batch["obs"], batch["action"]
        reward, done, next_obs = batch["reward"], batch["done"], batch["next_obs"]
        alpha = jnp.exp(state.log_alpha)  # the pre-update value throughout, as stable-baselines3

        # critic
        n_mean, n_log_std = self.dist(state.actor, next_obs)
        next_action, next_logp = sample_action(k_next, n_mean, n_log_std)
        q_next = self.critic_net.apply({"params": state.target}, next_obs, next_action)
        if cfg.critic_subset < cfg.critics:  # REDQ: the min over a random subset of the targets
            pick = jax.random.choice(jax.random.fold_in(key, 2), cfg.critics, (cfg.critic_subset,), replace=False)
            q_next = q_next[pick]
        q_next = jnp.min(q_next, axis=0) - alpha * next_logp
        y = jax.lax.stop_gradient(reward + (1.0 - done) * cfg.gamma * q_next)

        def critic_loss_fn(params):
            q = self.critic_net.apply({"params": params}, obs, action)
            return 0.5 * jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1)), q

        (critic_loss, q), g_critic = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic)
        upd, critic_opt = tx.update(g_critic, state.critic_opt, state.critic)
        critic = optax.apply_updates(state.critic, upd)

        # actor, against the updated critic; its sample's log-probabilities also drive the temperature
        def actor_loss_fn(params):
            m, ls = self.dist(params, obs)
            a, logp = sample_action(k_pi, m, ls)
            q_all = self.critic_net.apply({"params": critic}, obs, a)
            q_pi = jnp.min(q_all, axis=0) if cfg.critic_subset == cfg.critics else jnp.mean(q_all, axis=0)
            return jnp.mean(alpha * logp - q_pi), logp

        (actor_loss, logp), g_actor = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor)
        upd, actor_opt = tx.update(g_actor, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, upd)

        # temperature: descend -log_alpha (log pi + target entropy)
        logp_sg = jax.lax.stop_gradient(logp)
        alpha_loss, g_alpha = jax.value_and_grad(lambda la: -jnp.mean(la * (logp_sg + self.target_entropy)))(
            state.log_alpha
        )
        upd, alpha_opt = tx.update(g_alpha, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, upd)

        target = polyak(state.target, critic, cfg.tau)
        new = SACState(
            step=state.step + 1,
            actor=actor,
            critic=critic,
            target=target,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
        )
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": jnp.exp(log_alpha),
            "entropy": -jnp.mean(logp),
            "q": jnp.mean(q),
        }
        return new, metrics

    def update_many(self, state: SACState, buf: replay.Replay, key: jax.Array, k: int) -> tuple[SACState, dict]:
        """``k`` updates, each on a fresh batch from ``buf``, in one ``lax.scan``; metrics of the last."""

        def body(s, key):
            kb, ku = jax.random.split(key)
            batch = replay.sample(buf, kb, self.cfg.batch_size)
            return self.update(s, batch, ku)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, k))
        return state, jax.tree_util.tree_map(lambda m: m[-1], metrics)


def polyak(target, online, tau: float):
    """``(1 - tau) * target + tau * online``, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def transition_example(obs_dim: int, action_dim: int) -> dict:
    """The shapes of one stored transition (for :func:`jpg.replay.init`)."""
    return {
        "obs": jnp.zeros(obs_dim, jnp.float32),
        "action": jnp.zeros(action_dim, jnp.float32),
        "reward": jnp.zeros((), jnp.float32),
        "next_obs": jnp.zeros(obs_dim, jnp.float32),
        "done": jnp.zeros((), jnp.float32),
    }
