"""Validation of :mod:`jpg.sac` on gymnasium's Pendulum-v1 (not part of the test suite).

    python -m jpg.pendulum --steps 20000

Stable-baselines3's defaults (the same :class:`jpg.sac.SACConfig` the push policy uses),
one update per env step after 100 random steps; the action in (-1, 1) is scaled to the
pendulum's torque range (+-2). Prints the mean return of the last 10 episodes every 10
episodes and, at the end, after how many env steps the 10-episode mean first reached
-200 (solved, in the usual reading) and what it reached.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def run(steps: int = 20_000, seed: int = 0, log_every: int = 10) -> dict:
    import gymnasium as gym
    import jax

    from jpg import replay
    from jpg.sac import SAC, SACConfig, transition_example

    env = gym.make("Pendulum-v1")
    cfg = SACConfig(seed=seed)
    agent = SAC(cfg, 3, 1)
    state = agent.init(jax.random.PRNGKey(seed))
    buf = replay.init(min(cfg.buffer_size, steps), transition_example(3, 1))
    add = jax.jit(replay.add)
    update = jax.jit(lambda s, b, k: agent.update_many(s, b, k, cfg.updates_per_step))
    act = jax.jit(agent.act)
    key = jax.random.PRNGKey(seed + 1)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    returns, ep_ret, solved_at, curve = [], 0.0, None, []
    t0 = time.perf_counter()
    for t in range(steps):
        key, k_act, k_upd = jax.random.split(key, 3)
        if t < cfg.learning_starts:
            a = rng.uniform(-1, 1, 1).astype(np.float32)
        else:
            a = np.asarray(act(state.actor, obs.astype(np.float32), k_act))
        nxt, r, term, trunc, _ = env.step(2.0 * a)
        buf = add(buf, {"obs": obs, "action": a, "reward": r, "next_obs": nxt, "done": float(term)})
        ep_ret += float(r)
        obs = nxt
        if t + 1 >= cfg.learning_starts:
            state, _ = update(state, buf, k_upd)
        if term or trunc:
            returns.append(ep_ret)
            ep_ret = 0.0
            obs, _ = env.reset()
            mean10 = float(np.mean(returns[-10:]))
            curve.append({"steps": t + 1, "episode": len(returns), "mean10": mean10})
            if solved_at is None and len(returns) >= 10 and mean10 >= -200:
                solved_at = t + 1
            if len(returns) % log_every == 0:
                print(f"steps {t + 1:>6}  episodes {len(returns):>4}  mean return (last 10) {mean10:8.1f}", flush=True)
    env.close()
    return {
        "steps": steps,
        "episodes": len(returns),
        "final_mean10": float(np.mean(returns[-10:])) if returns else float("nan"),
        "best_mean10": max((c["mean10"] for c in curve if c["episode"] >= 10), default=float("nan")),
        "steps_to_minus_200": solved_at,
        "seconds": time.perf_counter() - t0,
        "curve": curve,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jpg.pendulum", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20_000, help="env steps (default 20,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="FILE", help="also write the result (with the learning curve) as JSON")
    args = p.parse_args(argv)
    if args.steps < 200:
        print("error: --steps must be at least 200 (one Pendulum episode)", file=sys.stderr)
        return 2
    res = run(args.steps, args.seed)
    print(
        f"Pendulum-v1: {res['episodes']} episodes in {res['steps']} steps ({res['seconds']:.0f} s); "
        f"mean return of the last 10: {res['final_mean10']:.1f} (best {res['best_mean10']:.1f}); "
        f"first 10-episode mean >= -200 after {res['steps_to_minus_200']} steps"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
