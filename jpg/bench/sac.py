"""SAC: updates per second, and what the training loop adds to the env's own time."""

from __future__ import annotations

import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from jpg import replay, rollout
from jpg.bench.common import _median_ms
from jpg.predictor import random_predictor
from jpg.recipe import load_recipe
from jpg.sac import SAC, SACConfig
from jpg.sim.env import PushGraspEnv


def _updates(out: dict[str, float], repeats: int, hidden: tuple[int, ...] = (256, 256)) -> None:
    """``updates_per_s_1_per_call``, ``updates_per_s`` (10 per call) and XLA's count of one
    update's work (``update_gflop``, ``update_gflop_per_s``) into ``out``."""
    agent = SAC(SACConfig(hidden=tuple(hidden)), 129, 3)
    state = agent.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    data = {
        "obs": rng.normal(size=(10_000, 129)).astype(np.float32),
        "action": rng.uniform(-1, 1, (10_000, 3)).astype(np.float32),
        "reward": rng.normal(size=10_000).astype(np.float32),
        "next_obs": rng.normal(size=(10_000, 129)).astype(np.float32),
        "done": np.zeros(10_000, np.float32),
    }
    buf = replay.Replay(
        {k: jnp.asarray(v) for k, v in data.items()}, jnp.asarray(0, jnp.int32), jnp.asarray(10_000, jnp.int32)
    )
    for k, name in ((1, "updates_per_s_1_per_call"), (10, "updates_per_s")):
        key = jax.random.PRNGKey(1)
        # compiled once, ahead of time: the same executable is timed and cost-analysed
        fn = jax.jit(lambda s, b, key, k=k: agent.update_many(s, b, key, k)).lower(state, buf, key).compile()
        state, _ = fn(state, buf, key)
        jax.block_until_ready(state)
        times = []
        for i in range(max(repeats // (2 if k > 1 else 1), 5)):
            key = jax.random.fold_in(key, i)
            t0 = time.perf_counter()
            state, m = fn(state, buf, key)
            jax.block_until_ready(state)
            times.append((time.perf_counter() - t0) / k)
        out[name] = 1.0 / float(np.median(times))
        if k == 1:  # XLA's own count of one update's floating-point work, and the rate it ran at
            cost = fn.cost_analysis()
            flops = (cost[0] if isinstance(cost, list) else cost or {}).get("flops")
            if flops:
                out["update_gflop"] = flops / 1e9
                out["update_gflop_per_s"] = flops / 1e9 * out[name]


def _loops(out: dict[str, float], repeats: int, chunk_ticks: int = 12, hidden: tuple[int, ...] | None = None) -> None:
    """``bare_push_ms`` and the sequential and overlapped loops' figures into ``out``, from
    chunks of ``chunk_ticks`` ticks, the agent's layers ``hidden`` wide (default: the recipe's)."""
    env = PushGraspEnv()
    pushes = []
    for i in range(max(repeats // 3, 5)):
        env.reset(seed=900_000 + i)
        t0 = time.perf_counter()
        env.step({"primitive": 0, "point": np.array([0.5, 0.0, 0.0], np.float32)})
        pushes.append(time.perf_counter() - t0)
    out["bare_push_ms"] = _median_ms(pushes)
    env.close()
    recipe_sac = load_recipe("train/default.toml").sac  # the loop as the default recipe runs it
    agent = replace(recipe_sac.agent, buffer_size=2000, learning_starts=0)
    if hidden is not None:
        agent = replace(agent, hidden=tuple(hidden))
    pred = random_predictor()
    enc, prob = pred.pure_functions()
    loops = {}  # the sequential and the overlapped loop, their chunks alternating
    for name in ("sequential", "overlapped"):
        cfg = rollout.SACStageConfig(
            tau_threshold=1.01,
            chunk_ticks=chunk_ticks,
            overlap_env=name == "overlapped",
            agent=agent,
        )
        host = rollout.PushHost(PushGraspEnv(), 900_000, cfg.max_pushes)
        latent = pred.ae_cfg.latent_dim
        policy = rollout.make_policy(cfg, latent)
        chunk = rollout.make_chunk(cfg, policy, host, enc, prob)
        carry = rollout.init_carry(cfg, policy.agent, latent, jax.random.PRNGKey(0))
        carry = chunk(carry, pred.ae_params, pred.gsp_params)  # compile + first scene
        int(carry.env_steps)
        loops[name] = {"chunk": chunk, "carry": carry, "host": host, "ratios": [], "per_push": []}
    for _ in range(max(repeats // 6, 3)):
        for lp in loops.values():
            host = lp["host"]
            e0, n0 = host.env_seconds, int(lp["carry"].env_steps)
            t0 = time.perf_counter()
            lp["carry"] = lp["chunk"](lp["carry"], pred.ae_params, pred.gsp_params)
            n1 = int(lp["carry"].env_steps)
            wall = time.perf_counter() - t0
            lp["ratios"].append(wall / (host.env_seconds - e0))
            lp["per_push"].append(wall / max(n1 - n0, 1))
    out["loop_updates_per_push"] = float(recipe_sac.agent.updates_per_step)
    for name, lp in loops.items():
        lp["host"].env.close()
        out[f"{name}_loop_ms_per_push"] = 1000 * float(np.median(lp["per_push"]))
        out[f"{name}_loop_overhead_pct"] = 100 * (float(np.median(lp["ratios"])) - 1)


def bench_sac(
    repeats: int = 30,
    progress: bool = True,
    chunk_ticks: int = 12,
    loop_hidden: tuple[int, ...] | None = None,
    update_hidden: tuple[int, ...] = (256, 256),
) -> dict[str, float]:
    """SAC updates/s ([256, 256], batch 256, observation 129, action 3): one update per jitted
    call, and 10 per call in a ``lax.scan`` (``updates_per_s``). Then the whole training loop
    at the default recipe's updates per push (jitted chunks of ticks, env through
    ``io_callback``, encoder + GSP + the updates), run both ways, their chunks alternating:
    ``sequential`` (each push's updates after it) and ``overlapped`` (``overlap_env``: while
    it). ``*_loop_overhead_pct`` is what the loop adds to the time spent inside the env,
    ``*_loop_ms_per_push`` its wall time per push (resets and grasps included), and
    ``bare_push_ms`` the env's push alone. Untrained encoder and GSP weights (the cost is
    the same); tau > 1 so every episode makes 5 pushes. ``update_gflop`` is one update's
    floating-point work as XLA counts it, ``update_gflop_per_s`` the rate one update per call
    ran at: with them, the least time the recipe's updates can add to a push in sequence.
    ``chunk_ticks``: the loops' ticks per chunk (fewer: a quicker, noisier figure; the tests').
    ``loop_hidden``: the loops' agent's layer widths, default the recipe's (the tests' are
    small: a loop's chunk compiles in seconds at [256, 256], and its figures' plumbing is the
    same at any width). ``update_hidden``: the timed updates' layer widths (the benchmark's
    [256, 256]; the tests' smaller)."""
    out: dict[str, float] = {}
    _updates(out, repeats, update_hidden)
    _loops(out, repeats, chunk_ticks, loop_hidden)
    return out
