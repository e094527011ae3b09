"""A privileged diagnostic, not a method to adopt: ``oracle_push``, the best of K pushes by the
GSP's own P, found by trying each one in the simulator.

Gated like ours. Before each push it tries ``CANDIDATES`` points drawn uniformly in the push
box (from the scene seed and the push's index) and the height heuristic's point: for each, the
env is rebuilt, reset to the scene and replayed through the pushes made so far (the simulator
is deterministic after ``env.rebuild()``), the candidate is pushed and P of the view after it is
computed (0 where the target left the workspace). Then the env is put back where it was, the
same way, and the episode pushes at the candidate with the highest P. It reads the simulator
(``privileged=True``) and costs some 18 pushes per push, so it is a ceiling, not a pusher: how
far the GSP's own P could take a one-step choice of push, and what that does to the tasks
completed. Each push's record holds the P the try predicted (``p_try``), which equals the P
the episode then sees when the replay is faithful, and the candidate chosen (``chosen``: the
index, ``CANDIDATES`` for the heuristic's point) and the P the heuristic's point would have given
(``p_heuristic``).

    JPG_ORACLE_WORKDIR=WORKDIR python -m jpg.evaluate --workdir WORKDIR --plugin experiments/oracle.py \\
        --methods ours,oracle_push,heuristic_gsp --tau 0.8 --scenes 300

Each push checks that the replay gave the episode's own view back, and stops with an error where
it did not (a hand-built case, reset with options the method does not know, is refused that way).
"""

import os

import numpy as np

from jpg.eval.methods import Method, register
from jpg.heuristic import heuristic_point

CANDIDATES = 16  # uniform points in the push box, besides the heuristic's


def _predictor(ctx):
    from jpg.predictor import load_gsp

    folder = os.environ.get("JPG_ORACLE_WORKDIR")
    if not folder:
        raise RuntimeError("oracle_push needs JPG_ORACLE_WORKDIR: the workdir whose autoencoder and GSP give P")
    return ctx.cached(("oracle_push", folder), lambda: load_gsp(folder))


def _start(ctx):
    env, seed, pred = ctx.sim, ctx.seed, _predictor(ctx)
    done: list[np.ndarray] = []

    def replay():
        env.rebuild()
        obs, info = env.reset(seed=seed)
        for a in done:
            obs, _, _, _, info = env.step({"primitive": 0, "point": a})
        return obs, info

    def push(obs, info, z, p):
        rng = np.random.default_rng([seed, 23, len(done)])
        cands = list(rng.uniform(-1, 1, (CANDIDATES, 3)).astype(np.float32))
        cands.append(heuristic_point(obs, info, ctx.scene, ctx.eval.heuristic_below_top_m))
        scores = []
        for c in cands:
            replay()
            after, _, _, _, got = env.step({"primitive": 0, "point": c})
            if got["target_in_workspace"]:
                scores.append(pred.encode_predict(after["rgb"], after["depth"], after["mask"])[1])
            else:
                scores.append(0.0)
        best = int(np.argmax(scores))
        back, _ = replay()  # back where the episode was
        if not np.array_equal(back["depth"], obs["depth"]):
            raise RuntimeError(
                f"oracle_push: replaying scene {seed} did not give the episode's view back "
                "(a hand-built case, or a simulator that is not deterministic)"
            )
        done.append(np.asarray(cands[best], np.float32))
        return done[-1], {"p_try": float(scores[best]), "chosen": best, "p_heuristic": float(scores[-1])}

    return push


register(
    Method(
        "oracle_push",
        _start,
        gated=True,
        privileged=True,
        settings=lambda cfg: {"candidates": CANDIDATES, "heuristic_below_top_m": cfg.heuristic_below_top_m},
        doc="the best of 17 pushes by P, tried in the simulator (a ceiling, privileged)",
    )
)
