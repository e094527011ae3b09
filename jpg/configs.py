"""The stages' configurations: the frozen dataclasses a recipe's sections load into.

Importing this module costs nothing but the standard library: no JAX, Flax, optax or
PyBullet. The implementations import their configuration from here, never the other way
round, so that reading and checking a recipe (:mod:`jpg.recipe`) needs none of them.

* :class:`RunConfig` (``[run]``, :mod:`jpg.executor`): where the parallel stages run;
* :class:`CollectConfig` (``[collect]``, :mod:`jpg.data`);
* :class:`AEConfig` (``[ae]``, :mod:`jpg.autoencoder`);
* :class:`GSPConfig` (``[gsp]``, :mod:`jpg.gsp`);
* :class:`SACConfig` (``[sac.agent]``, :mod:`jpg.sac`) and :class:`SACStageConfig`
  (``[sac]``, ``[sac_no_gsp]``, :mod:`jpg.rollout`).

The names of the choices the implementations define (``LOSSES``, ``CALIBRATIONS``,
``GSP_REWARDS``) live here too; their modules check at import that they implement
exactly these.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields

from jpg.config import bounds, choices

LOSSES = ("focal", "bce", "weighted_bce", "smoothed_bce", "pairwise_auc")  # jpg.losses
CALIBRATIONS = ("none", "temperature", "isotonic")  # jpg.calibration
GSP_REWARDS = ("gsp",)  # the rewards computed from P (ours); "latent" is the baseline's (jpg.rollout)


@dataclass(frozen=True)
class RunConfig:
    """The ``[run]`` section of a recipe: where the parallel stages run (no result depends on it)."""

    executor: str = field(default="local", metadata=choices("local", "inline", "ray"))
    address: str | None = None  # ray only: None starts Ray here; "auto" or "host:port" joins a cluster
    workers: int = field(default=0, metadata=bounds(0, 4096))  # 0: one per CPU (local), all CPUs (ray)

    def _check(self) -> str | None:
        if self.address is not None and self.executor != "ray":
            return "'address' is for executor = 'ray'"
        if self.address not in (None, "auto") and not _host_port(self.address):
            return f"'address' must be 'auto' or 'host:port', got {self.address!r}"
        return None


def _host_port(address: str) -> tuple[str, int] | None:
    host, _, port = address.rpartition(":")
    ok = host and re.fullmatch(r"[0-9]{1,5}", port) and 0 < int(port) < 65536  # str.isdigit takes "²"
    return (host, int(port)) if ok else None


@dataclass(frozen=True)
class CollectConfig:
    """The ``[collect]`` section of a recipe."""

    num_attempts: int = field(default=6000, metadata=bounds(1, 10_000_000))
    shard_size: int = field(default=100, metadata=bounds(1, 100_000))
    push_share: float = field(default=0.5, metadata=bounds(0.0, 1.0))
    max_pushes: int = field(default=4, metadata=bounds(1, 5))
    # Scene seeds are first_seed, first_seed + 1, ...; evaluation uses seeds far away.
    first_seed: int = field(default=1_000_000, metadata=bounds(0, 2**40))
    val_percent: int = field(default=10, metadata=bounds(0, 50))
    test_percent: int = field(default=10, metadata=bounds(0, 50))
    scene: str = "envs/clutter11.toml"
    # A second round: this share of the pushed attempts push with the `ours` policy of
    # policy_run, a finished `python -m jpg.train` workdir (a path, relative to where the
    # command runs), instead of at random points.
    policy_run: str = ""
    policy_share: float = field(default=0.0, metadata=bounds(0.0, 1.0))


@dataclass(frozen=True)
class AEConfig:
    """The ``[ae]`` section of a recipe."""

    latent_dim: int = field(default=128, metadata=bounds(2, 4096))
    channels: tuple[int, ...] = field(default=(32, 64, 128, 256), metadata=bounds(1, 2048))
    mask_weight: float = field(default=20.0, metadata=bounds(1.0, 1000.0))
    height_scale_m: float = field(default=0.1, metadata=bounds(0.001, 10.0))
    batch_size: int = field(default=128, metadata=bounds(1, 8192))
    epochs: int = field(default=20, metadata=bounds(1, 10_000))
    learning_rate: float = field(default=1e-3, metadata=bounds(1e-6, 1.0))
    weight_decay: float = field(default=1e-4, metadata=bounds(0.0, 1.0))
    augment: bool = True  # random rotations by 90 degrees and flips of the whole view
    centre_on_target: bool = False
    align_to_target: bool = True  # centre *and* turn the mask's long axis to the image rows
    align_zoom: float = field(default=1.5, metadata=bounds(0.25, 8.0))  # with align: magnify about the target
    aux_gsp_weight: float = field(default=3.0, metadata=bounds(0.0, 100.0))
    seed: int = field(default=0, metadata=bounds(0, 2**31 - 1))

    def _check(self) -> str | None:
        if not self.channels:
            return "'channels' must list at least one layer"
        return None


@dataclass(frozen=True)
class GSPConfig:
    """The ``[gsp]`` section of a recipe."""

    hidden: tuple[int, ...] = field(default=(256, 256), metadata=bounds(1, 8192))
    dropout: float = field(default=0.1, metadata=bounds(0.0, 0.9))
    loss: str = field(default="focal", metadata=choices(*LOSSES))
    focal_alpha: float = field(default=0.5, metadata=bounds(0.0, 1.0))
    focal_gamma: float = field(default=2.0, metadata=bounds(0.0, 10.0))
    pos_weight: float = field(default=0.0, metadata=bounds(0.0, 100.0))  # 0: n_neg / n_pos
    smoothing: float = field(default=0.1, metadata=bounds(0.0, 0.5))
    learning_rate: float = field(default=1e-3, metadata=bounds(1e-6, 1.0))
    weight_decay: float = field(default=1e-2, metadata=bounds(0.0, 1.0))
    warmup_epochs: int = field(default=3, metadata=bounds(0, 1000))
    epochs: int = field(default=200, metadata=bounds(1, 100_000))
    batch_size: int = field(default=256, metadata=bounds(1, 65536))
    patience: int = field(default=20, metadata=bounds(1, 100_000))
    seed: int = field(default=0, metadata=bounds(0, 2**31 - 1))
    # fitted on the validation split after training (jpg/calibration.py); applied to every P
    calibration: str = field(default="temperature", metadata=choices(*CALIBRATIONS))


@dataclass(frozen=True)
class SACConfig:
    """The SAC hyper-parameters (stable-baselines3's defaults)."""

    hidden: tuple[int, ...] = field(default=(256, 256), metadata=bounds(1, 8192))
    learning_rate: float = field(default=3e-4, metadata=bounds(1e-7, 1.0))
    batch_size: int = field(default=256, metadata=bounds(1, 65536))
    tau: float = field(default=0.005, metadata=bounds(0.0, 1.0))
    gamma: float = field(default=0.99, metadata=bounds(0.0, 1.0))
    buffer_size: int = field(default=100_000, metadata=bounds(1, 10_000_000))
    learning_starts: int = field(default=100, metadata=bounds(0, 10_000_000))
    updates_per_step: int = field(default=1, metadata=bounds(1, 1000))
    init_alpha: float = field(default=1.0, metadata=bounds(1e-8, 1e3))
    target_entropy: float | None = None  # None: -action_dim
    seed: int = field(default=0, metadata=bounds(0, 2**31 - 1))
    # the critic ensemble (REDQ, Chen et al. 2021): `critics` Q-networks; the TD target is the
    # min over `critic_subset` of the target copies drawn afresh each update, and the actor
    # ascends the mean of all (the min of both when the two are equal: SAC's clipped double Q)
    critics: int = field(default=2, metadata=bounds(1, 64))
    critic_subset: int = field(default=2, metadata=bounds(1, 64))
    layer_norm: bool = False  # LayerNorm after each hidden layer of the critics (RLPD)

    def _check(self) -> str | None:
        if self.critic_subset > self.critics:
            return f"critic_subset ({self.critic_subset}) cannot exceed critics ({self.critics})"
        return None


# settings measured and not adopted, {key: why it is gone}: a config naming one is refused
# (jpg.config.from_dict). The reward "gsp_gain" went with them. Findings: docs/results/.
_GONE = "was removed on 2026-12-17 (not adopted; docs/results; its code is in commit cd9d882)"
REMOVED_OFF = {  # each one's value that left it off: what a run stored by the code before wrote
    "heuristic_share": 0.0,  # a share of the pushes at the height heuristic's point
    "still_reward": None,  # another value for a push that moved nothing
    "skip_threshold": None,  # the bar for skipping a scene (now always tau_threshold)
}
REMOVED = dict.fromkeys(REMOVED_OFF, _GONE)


@dataclass(frozen=True)
class SACStageConfig:
    """One SAC training run (the ``[sac]`` section of a recipe; ``[sac_no_gsp]`` too)."""

    reward: str = field(default="gsp", metadata=choices(*GSP_REWARDS, "latent"))
    total_steps: int = field(default=1500, metadata=bounds(1, 10_000_000))  # env pushes
    tau_threshold: float = field(default=0.5, metadata=bounds(0.0, 1.01))  # P that ends an episode
    max_pushes: int = field(default=5, metadata=bounds(1, 100))
    # Eq. 2's 0.5: a push is paid 1 + dP when P(s') is above it, else -1 ("gsp" reward)
    reward_threshold: float = field(default=0.5, metadata=bounds(0.0, 1.0))
    latent_delta: float = field(default=0.02, metadata=bounds(0.0, 10.0))  # latent reward
    grasp_reward: float = field(default=1.0, metadata=bounds(-100.0, 100.0))  # latent reward
    # the reward of a push that sends the target out of the workspace (a terminal transition),
    # with either reward; -1 is Eq. 2's failure value
    out_reward: float = field(default=-1.0, metadata=bounds(-100.0, 0.0))
    chunk_ticks: int = field(default=50, metadata=bounds(1, 100_000))
    ckpt_every: int = field(default=2, metadata=bounds(1, 100_000))  # chunks
    first_seed: int = field(default=2_000_000, metadata=bounds(0, 2**62))
    # "target": the policy's push point is in the frame of the autoencoder's aligned view
    # (turned with the target's long axis), so what it sees and where it acts agree;
    # "world": the env's box axes as they are.
    action_frame: str = field(default="target", metadata=choices("target", "world"))
    # N > 0: the policy also sees an N x N grid of the heights in the push box, read off the
    # depth image in its own frame (jpg.policy.Heights); 0: the latent (and P) alone
    heights: int = field(default=0, metadata=bounds(0, 32))
    # true: the policy also sees where the target is in the view (the workspace), in its frame
    position: bool = False
    # true: a push's SAC updates run while the env pushes (the env in a host thread, the
    # updates on the jitted side), on the buffer before that push's transition, which they
    # would otherwise include; false: one after the other, as runs made before it was added
    overlap_env: bool = False
    agent: SACConfig = field(default_factory=SACConfig)
    _removed = REMOVED  # not a field: read by jpg.config.from_dict

    def _check(self) -> str | None:
        if self.agent.batch_size > self.agent.buffer_size:
            return f"agent.batch_size ({self.agent.batch_size}) cannot exceed agent.buffer_size"
        # a setting the chosen reward never reads is refused rather than silently ignored
        defaults = {f.name: f.default for f in fields(self)}
        unused = {"gsp": ("latent_delta", "grasp_reward"), "latent": ("reward_threshold",)}[self.reward]
        for name in unused:
            if getattr(self, name) != defaults[name]:
                return (
                    f"{name} = {getattr(self, name)!r} is not used by reward = {self.reward!r} "
                    f"(it would be silently ignored); remove it or leave it at {defaults[name]!r}"
                )
        return None
