"""The SAC training loop: a jitted ``lax.scan`` over env ticks, the env reached through
``jax.experimental.io_callback(..., ordered=True)``.

One **tick** of the scan does, inside one jit: pick the action (random for the first
``learning_starts`` pushes, then a sample of the policy), call the host (the PyBullet
env) with what to do, encode the returned observation with the frozen autoencoder,
compute P with the frozen GSP, compute the reward, write the transition into the replay
buffer and run the SAC update(s). What the host does depends on the tick's *mode*,
decided by the previous tick inside the jit:

* ``PUSH``: push at the action's point; the tick's transition is stored and learnt from.
  With the latent reward, the episode's last push is followed in the same tick by the
  grasp, whose outcome is part of that transition's reward.
* ``END``: the episode is over (P reached tau, ``max_pushes`` pushes, or the target left
  the workspace): grasp (if the target is still in the workspace and no grasp was made
  yet), record the outcome, and reset to the next scene.
* ``SKIP``: the new scene's P is already >= tau, so it needs no push (paper's rule):
  count it and reset to the next scene.
* ``START``: the first tick of a run: reset to the first scene.

Two rewards (``SACStageConfig.reward``):

* ``gsp``, the paper's Eq. 2: ``R = 1 + (P(s') - P(s))`` if ``P(s') > 0.5`` else ``-1``;
  the episode terminates when ``P(s') >= tau``; the grasp is recorded, not rewarded.
  ``reward_threshold`` is Eq. 2's 0.5; set to the training ``tau``, every push short of
  tau costs -1 and the one that reaches it is paid, which trains pushes that reach a
  tau above 0.5 without paying for hovering below it.
* ``latent``, the paper's SAC baseline without the predictor: ``+1`` when the latent
  moved (relative change above ``latent_delta``), else ``-1``, and ``grasp_reward``
  added to the last push when the grasp succeeds (the grasp is made in the last push's
  tick, so no update ever samples that transition without it); always ``max_pushes``
  pushes.

With either reward, a push that sends the target out of the workspace is a failure: the
transition is terminal with reward ``out_reward`` (-1, Eq. 2's failure value, unless set), and P of a view without
target pixels is 0 (:func:`jpg.predictor.without_target_is_zero`), not the GSP's guess on
a view it never saw. Options measured and not adopted are gone (:data:`REMOVED`; their
findings are in docs/results/).

What the agent sees and where it pushes is :class:`jpg.policy.Policy`'s (shared with the
evaluation). The scan's state is a :class:`Carry`; each tick sends the host
(:class:`jpg.host.PushHost`) the episode's :class:`~jpg.host.EpisodeStats` and gets a
:class:`~jpg.host.HostReply` back.

:func:`train` runs the scan in chunks of ``chunk_ticks`` ticks; between chunks the
Python loop writes the episodes' JSON lines, updates the progress bar and (every
``ckpt_every`` chunks) checkpoints the SAC state, the buffer (its stored rows only:
:func:`jpg.replay.filled`), the RNG and the host's scene counter. The env's state is not
pickled: on resume the host resets to the episode's seed and replays the pushes made so
far (the simulator is deterministic), so a resumed run gives the same result as an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from jax.experimental import io_callback

from jpg import ckpt, plots, replay
from jpg import files as files_lib
from jpg import policy as policy_lib
from jpg.config import to_dict
from jpg.configs import GSP_REWARDS, SACStageConfig
from jpg.host import END, PUSH, SKIP, START, EpisodeStats, PushHost
from jpg.policy import Heights, Policy
from jpg.predictor import without_target_is_zero
from jpg.progress import bar as progress_bar
from jpg.sac import SAC, SACState, transition_example
from jpg.workdir import SACRun

_READY = jax.ShapeDtypeStruct((), jnp.int32)  # what PushHost.start returns
METRICS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q")


# ------------------------------------------------------------------ jitted side
class Carry(struct.PyTreeNode):
    """The scan's state between ticks (and what a checkpoint holds)."""

    sac: SACState
    buf: replay.Replay
    key: jax.Array
    z: jax.Array  # the latest observation's latent (latent_dim,)
    p: jax.Array  # its P
    h: jax.Array  # what the policy sees of it besides z and P (Policy.image_features; often empty)
    theta: jax.Array  # the angle of the policy's frame in that observation (Policy.frame)
    p_start: jax.Array  # P at the episode's first observation
    mode: jax.Array  # what the next tick asks of the host: PUSH, END, SKIP or START
    pushes: jax.Array  # pushes made in this episode
    ep_return: jax.Array
    env_steps: jax.Array  # pushes made in the whole run
    metrics: dict  # the last update's figures (METRICS)


def _carry_state(c: Carry) -> dict:
    """A :class:`Carry`'s checkpoint state: its fields in order, without ``h`` where it is
    empty (a policy that sees z and P alone), so such a run saves the state it saved before
    policies could see more (bit for bit) and resumes from a checkpoint made then."""
    names = [f.name for f in dataclasses.fields(c)]
    return {n: serialization.to_state_dict(getattr(c, n)) for n in names if n != "h" or np.size(c.h)}


def _carry_from_state(c: Carry, state: dict) -> Carry:
    names = [f.name for f in dataclasses.fields(c) if f.name != "h" or "h" in state]
    return c.replace(**{n: serialization.from_state_dict(getattr(c, n), state[n], name=n) for n in names})


serialization.register_serialization_state(Carry, _carry_state, _carry_from_state, override=True)


def make_policy(
    cfg: SACStageConfig, latent_dim: int, aligned: bool = True, z_mean=None, z_std=None, scene=None
) -> Policy:
    """The :class:`~jpg.policy.Policy` a run trains; ``z_mean``/``z_std`` default to 0 and 1.
    ``scene`` (the env's :class:`~jpg.sim.config.SceneConfig`: its camera and push box) is
    needed when the policy sees the heights (``cfg.heights``)."""
    z_mean = np.zeros(latent_dim, np.float32) if z_mean is None else z_mean
    z_std = np.ones(latent_dim, np.float32) if z_std is None else z_std
    heights = None
    if cfg.heights:
        if scene is None:
            raise ValueError(f"heights = {cfg.heights}: the policy reads the push box's heights; give the scene")
        heights = Heights.of_scene(cfg.heights, scene)
    uses_p = cfg.reward in GSP_REWARDS
    return Policy.create(cfg.agent, uses_p, cfg.action_frame, aligned, z_mean, z_std, heights, cfg.position)


def init_carry(cfg: SACStageConfig, agent: SAC, latent_dim: int, key: jax.Array, image_dim: int = 0) -> Carry:
    k_init, k_run = jax.random.split(key)
    buf = replay.init(cfg.agent.buffer_size, transition_example(agent.obs_dim, agent.action_dim))
    return Carry(
        sac=agent.init(k_init),
        buf=buf,
        key=k_run,
        z=jnp.zeros(latent_dim, jnp.float32),
        p=jnp.zeros((), jnp.float32),
        h=jnp.zeros((image_dim,), jnp.float32),
        theta=jnp.zeros((), jnp.float32),
        p_start=jnp.zeros((), jnp.float32),
        mode=jnp.asarray(START, jnp.int32),
        pushes=jnp.zeros((), jnp.int32),
        ep_return=jnp.zeros((), jnp.float32),
        env_steps=jnp.zeros((), jnp.int32),
        metrics={k: jnp.zeros((), jnp.float32) for k in METRICS},
    )


_CHUNKS: OrderedDict = OrderedDict()  # compiled chunks by what their computation depends on
_MAX_CHUNKS = 8
_HOSTS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()  # the hosts the chunks call, by index
_NEXT_HOST = itertools.count()


def _host_call(i, *args):
    return _HOSTS[int(i)](*args)


def _host_start(i, *args):
    return _HOSTS[int(i)].start(*args)


def _host_finish(i, *args):
    return _HOSTS[int(i)].finish(*args)


def make_chunk(cfg: SACStageConfig, policy: Policy, host: PushHost, encode, prob):
    """``chunk(carry, ae_params, gsp_params) -> carry``: ``cfg.chunk_ticks`` ticks, jitted.

    ``encode(ae_params, rgb, depth, mask) -> (B, latent)`` and ``prob(gsp_params, z) -> (B,)``
    are the frozen predictor's pure functions; ``policy`` says what the agent sees and in
    which frame it pushes (:func:`make_policy`).

    The compiled chunk is kept (the last few, in this process) and reused by a later run
    whose computation is the same: the same settings but for the scene seeds, the length
    of the run and the agent's initial seed, the same policy settings and latent
    standardisation, the same predictor functions and observation shapes. A resumed run, or
    another training seed in the same process, then compiles nothing again. The host is
    not part of the computation: the chunk calls the host whose index it is given. Nor are
    the thresholds, rewards and learning start (:func:`_knobs`): the chunk takes them as
    values, so runs that differ only in them share one compiled chunk.
    """
    index = next(_NEXT_HOST)
    _HOSTS[index] = host
    knobs = _knobs(cfg)
    plain = SACStageConfig()  # the knobs' defaults, which every reward accepts
    neutral = replace(
        cfg,
        first_seed=0,
        total_steps=1,
        ckpt_every=1,
        agent=replace(cfg.agent, seed=0, learning_starts=0),
        **{k: getattr(plain, k) for k in _KNOBS},
    )
    key = (
        json.dumps(to_dict(neutral)),
        policy.uses_p,
        policy.heights,
        policy.position,
        policy.action_frame,
        policy.aligned,
        policy.z_mean.tobytes(),
        policy.z_std.tobytes(),
        encode,
        prob,
        tuple((s.shape, str(s.dtype)) for s in host.shapes),
    )
    if key not in _CHUNKS:
        _CHUNKS[key] = _compile_chunk(cfg, policy, host.shapes, encode, prob)
        while len(_CHUNKS) > _MAX_CHUNKS:
            _CHUNKS.popitem(last=False)
    _CHUNKS.move_to_end(key)
    compiled, i = _CHUNKS[key], jnp.asarray(index, jnp.int32)
    return lambda c, ae_params, gsp_params: compiled(c, ae_params, gsp_params, i, knobs)


# the settings a chunk takes as values, not as constants of its computation (and the agent's
# learning_starts)
_KNOBS = ("tau_threshold", "reward_threshold", "latent_delta", "grasp_reward", "out_reward")


def _knobs(cfg: SACStageConfig) -> dict[str, jax.Array]:
    """:data:`_KNOBS` of ``cfg`` (float32) and the agent's ``learning_starts`` (int32): the
    values the chunk takes."""
    out = {k: jnp.asarray(getattr(cfg, k), jnp.float32) for k in _KNOBS}
    out["learning_starts"] = jnp.asarray(cfg.agent.learning_starts, jnp.int32)
    return out


def _compile_chunk(cfg: SACStageConfig, policy: Policy, shapes, encode, prob):
    """The jitted ``chunk(carry, ae_params, gsp_params, host_index, knobs) -> carry``
    (``knobs``: :func:`_knobs`)."""
    agent = policy.agent
    sac_cfg = cfg.agent
    use_p = cfg.reward in GSP_REWARDS

    def tick(c: Carry, key, ae_params, gsp_params, host, kn) -> tuple[Carry, None]:
        k_rand, k_act, k_upd = jax.random.split(key, 3)
        is_push = c.mode == PUSH
        o = policy.features(c.z, c.p, c.h)
        random_a = jax.random.uniform(k_rand, (agent.action_dim,), minval=-1.0, maxval=1.0)
        policy_a, _ = policy.act(c.sac.actor, c.z, c.p, c.theta, k_act, c.h)
        a = jnp.where(c.env_steps < kn["learning_starts"], random_a, policy_a)
        pushes2 = c.pushes + 1
        trunc = pushes2 >= cfg.max_pushes
        # the latent reward's grasp bonus: grasp in the same tick as the last push, so that
        # the transition is stored with it before any update can sample it
        grasp_after = is_push & trunc & (not use_p)
        stats = EpisodeStats(c.ep_return, c.p_start, c.p, c.pushes, c.env_steps, c.metrics["alpha"])
        env_steps = c.env_steps + is_push.astype(jnp.int32)
        world_a = policy.to_world(a, c.theta)

        def learn_from(buf, key):  # this push's updates (none before learning starts)
            learn = is_push & (env_steps >= kn["learning_starts"]) & (buf.size >= 1)
            return jax.lax.cond(
                learn,
                lambda s: agent.update_many(s, buf, key, sac_cfg.updates_per_step),
                lambda s: (s, c.metrics),
                c.sac,
            )

        if cfg.overlap_env:  # the updates run while the host's thread works the env
            ready = io_callback(_host_start, _READY, host, c.mode, world_a, grasp_after, stats, ordered=True)
            sac_state, metrics = learn_from(c.buf, jax.random.fold_in(k_upd, ready))
            reply = io_callback(_host_finish, shapes, host, ready, metrics["alpha"], ordered=True)
        else:
            reply = io_callback(_host_call, shapes, host, c.mode, world_a, grasp_after, stats, ordered=True)
        z2 = encode(ae_params, reply.rgb[None], reply.depth[None], reply.mask[None])[0]
        p2 = without_target_is_zero(prob(gsp_params, z2[None]), reply.mask[None])[0]
        h2 = policy.image_features(reply.depth, reply.mask)
        out = reply.left_workspace
        if use_p:  # Eq. 2
            r = jnp.where(p2 > kn["reward_threshold"], 1.0 + (p2 - c.p), -1.0)
            term = (p2 >= kn["tau_threshold"]) | out
        else:
            moved = jnp.linalg.norm(z2 - c.z) > kn["latent_delta"] * (jnp.linalg.norm(c.z) + 1e-6)  # the scene changed
            r = jnp.where(moved, 1.0, -1.0) + jnp.where(reply.grasp_success, kn["grasp_reward"], 0.0)
            term = out
        r = jnp.where(out, kn["out_reward"], r)  # pushing the target out of the workspace fails the episode
        trans = {
            "obs": o,
            "action": a,
            "reward": r,
            "next_obs": policy.features(z2, p2, h2),
            "done": term.astype(jnp.float32),
        }
        buf = replay.add(c.buf, trans, valid=is_push)
        if not cfg.overlap_env:
            sac_state, metrics = learn_from(buf, k_upd)
        fresh_next = jnp.where(use_p & (p2 >= kn["tau_threshold"]), SKIP, PUSH)
        next_mode = jnp.where(is_push, jnp.where(term | trunc, END, PUSH), fresh_next).astype(jnp.int32)
        new = Carry(
            sac=sac_state,
            buf=buf,
            key=c.key,
            z=z2,
            p=p2,
            h=h2,
            theta=policy.frame(reply.mask),
            p_start=jnp.where(is_push, c.p_start, p2),
            mode=next_mode,
            pushes=jnp.where(is_push, pushes2, 0).astype(jnp.int32),
            ep_return=jnp.where(is_push, c.ep_return + r, 0.0),
            env_steps=env_steps,
            metrics=metrics,
        )
        return new, None

    def chunk(c: Carry, ae_params, gsp_params, host, kn) -> Carry:
        key, sub = jax.random.split(c.key)
        body = lambda carry, k: tick(carry, k, ae_params, gsp_params, host, kn)
        c, _ = jax.lax.scan(body, c, jax.random.split(sub, cfg.chunk_ticks))
        return c.replace(key=key)

    return jax.jit(chunk)


# ------------------------------------------------------------------ the training loop
@dataclass
class RunResult:
    episodes: list[dict]
    carry: Carry
    host: PushHost
    seconds: float
    ticks: int


def train(
    cfg: SACStageConfig,
    predictor,
    env,
    out_dir: str | Path | SACRun,
    z_mean=None,
    z_std=None,
    progress: bool = True,
    stop_after_chunks: int | None = None,
    ckpt_dir: str | Path | None = None,
    bar_position: int = 0,
) -> RunResult:
    """Train one SAC push policy; resumable.

    ``out_dir`` is a :class:`~jpg.workdir.SACRun` (a workdir's ``Workdir.sac(policy)``) or a
    folder, laid out as ``SACRun.under(out_dir)`` (``ckpt_dir`` overrides its checkpoint
    folder). Writes the episodes' JSON lines (one per finished episode) and the summary,
    checkpoints the training state (SAC state + buffer + RNG + host counters) every
    ``cfg.ckpt_every`` chunks, and at the end the trained policy (:func:`jpg.policy.save`).
    ``stop_after_chunks`` stops early (after a checkpoint), to test resuming.
    """
    run = out_dir if isinstance(out_dir, SACRun) else SACRun.under(out_dir)
    if ckpt_dir is not None:
        run = replace(run, ckpt=Path(ckpt_dir))
    run.root.mkdir(parents=True, exist_ok=True)
    latent_dim = predictor.ae_cfg.latent_dim
    policy = make_policy(cfg, latent_dim, predictor.ae_cfg.align_to_target, z_mean, z_std, env.cfg)
    agent = policy.agent
    host = PushHost(env, cfg.first_seed, cfg.max_pushes, cfg.grasp_reward if cfg.reward == "latent" else 0.0)
    encode, prob = predictor.pure_functions()
    chunk = make_chunk(cfg, policy, host, encode, prob)
    carry = init_carry(cfg, agent, latent_dim, jax.random.PRNGKey(cfg.agent.seed), policy.image_dim)
    chunks_done, seconds = 0, 0.0
    if ckpt.latest_step(run.ckpt) is not None:
        meta = ckpt.metadata(run.ckpt)["user"]
        # the buffer is saved with its stored rows only (older checkpoints: all of them)
        rows = int(meta.get("buffer_rows", carry.buf.capacity))
        small = carry.replace(buf=replay.first_rows(carry.buf, rows))
        carry = ckpt.restore(run.ckpt, template={"carry": small})["carry"]
        if rows != cfg.agent.buffer_size:
            carry = carry.replace(buf=replay.pad(carry.buf, cfg.agent.buffer_size))
        host.restore(meta["host"])
        chunks_done, seconds = meta["chunks"], meta["seconds"]
        _truncate_lines(run.episodes, meta["host"]["num_episodes"])
    elif run.episodes.exists():
        run.episodes.unlink()
    done_steps = int(carry.env_steps)
    bar = progress_bar(
        total=cfg.total_steps,
        initial=min(done_steps, cfg.total_steps),
        desc=f"sac ({cfg.reward} reward)",
        unit="push",
        progress=progress,
        position=bar_position,
    )
    ran = 0
    t_start = time.perf_counter()
    with open(run.episodes, "a") as log:
        while int(carry.env_steps) < cfg.total_steps:
            t0 = time.perf_counter()
            carry = chunk(carry, predictor.ae_params, predictor.gsp_params)
            steps_now = int(carry.env_steps)  # blocks until the chunk is done
            seconds += time.perf_counter() - t0
            for ep in host.episodes:
                log.write(json.dumps(ep) + "\n")
            log.flush()
            recent = host.episodes[-20:]
            host.episodes = []
            chunks_done += 1
            ran += 1
            bar.update(min(steps_now, cfg.total_steps) - bar.n)
            if recent:
                bar.set_postfix(
                    ret=f"{np.mean([e['return'] for e in recent]):.2f}",
                    grasp=f"{np.mean([e['grasp_success'] for e in recent]):.2f}",
                )
            last = steps_now >= cfg.total_steps
            if last or chunks_done % cfg.ckpt_every == 0:
                meta = {
                    "host": host.state(),
                    "chunks": chunks_done,
                    "seconds": seconds,
                    "env_steps": steps_now,
                    "config": to_dict(cfg),
                    "buffer_rows": int(carry.buf.size),  # the buffer's stored rows: all it saves
                }
                kept = carry.replace(buf=replay.filled(carry.buf))
                ckpt.save(run.ckpt, chunks_done, {"carry": jax.device_get(kept)}, meta, keep=2)
                if stop_after_chunks is not None and ran >= stop_after_chunks:
                    break
    bar.close()
    if int(carry.env_steps) >= cfg.total_steps:
        policy_lib.save(
            run.policy,
            policy,
            carry.sac.actor,
            chunks_done,
            {"env_steps": int(carry.env_steps)},
            critic=carry.sac.critic,
        )
    episodes = read_episodes(run.episodes)
    summary = summarise(episodes, host, seconds, cfg)
    files_lib.write_json(run.summary, summary)
    return RunResult(episodes, carry, host, time.perf_counter() - t_start, chunks_done * cfg.chunk_ticks)


def _truncate_lines(path: Path, n: int) -> None:
    if not path.exists():
        return
    lines = path.read_text().splitlines()[:n]
    files_lib.write_lines(path, lines)


def read_episodes(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summarise(episodes: list[dict], host: PushHost, seconds: float, cfg: SACStageConfig) -> dict:
    n = len(episodes)
    last = episodes[-max(n // 5, 1) :] if n else []
    mean = lambda key, eps: float(np.mean([e[key] for e in eps])) if eps else math.nan
    return {
        "reward": cfg.reward,
        "episodes": n,
        "first_seed": cfg.first_seed,
        "next_seed": host.next_seed,
        "skipped_scenes": host.skipped,
        "env_steps": sum(e["pushes"] for e in episodes),
        "seconds": seconds,
        "mean_return": mean("return", episodes),
        "mean_return_last_fifth": mean("return", last),
        "grasp_success": mean("grasp_success", episodes),
        "grasp_success_last_fifth": mean("grasp_success", last),
        "mean_pushes_last_fifth": mean("pushes", last),
    }


def plot_curves(runs: dict[str, list[dict]], reward_path: Path, success_path: Path, window: int = 50) -> None:
    """The training reward per episode (paper's Fig. 4) and grasp success over training (Fig. 6)."""

    def smooth(x):  # trailing mean over up to ``window`` episodes
        c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
        end = np.arange(1, len(x) + 1)
        start = np.maximum(end - window, 0)
        return (c[end] - c[start]) / (end - start)

    for path, key, ylabel, title in (
        (reward_path, "return", "episode return", "SAC training reward"),
        (success_path, "grasp_success", "grasp success rate", "Grasp success over training"),
    ):
        fig, ax = plots.subplots(figsize=(6.5, 4))
        for name, eps in runs.items():
            if not eps:
                continue
            x = np.arange(1, len(eps) + 1)
            y = [float(e[key]) for e in eps]
            if key == "return":
                ax.plot(x, y, alpha=0.2, lw=0.8)
                ax.plot(x, smooth(y), lw=2, color=ax.lines[-1].get_color(), label=f"{name} ({window}-episode mean)")
            else:
                ax.plot(x, smooth(y), lw=2, label=f"{name} ({window}-episode mean)")
        ax.set_xlabel("training episode")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
        plots.save(fig, path)
