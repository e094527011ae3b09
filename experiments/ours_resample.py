"""A method outside the package, registered through the public registry: ``ours_resample``.

Ours, except that after a push that moved P by less than ``STILL_P`` the next push is a
sample of the policy's Gaussian (a key from the scene seed and the push's index) instead
of its mean: the mean action is a function of the view, so after a push that changed
nothing it repeats that push. Measured on validation scenes and not adopted (docs/results/);
kept here as the example of a plugin. Each push's record says whether it was sampled
(``resampled``).

    python -m jpg.evaluate --workdir runs/default --plugin experiments/ours_resample.py \\
        --methods ours,ours_resample
"""

import jax

from jpg.eval.methods import Method, register

STILL_P = 0.01  # a push that moved P by less than this is taken to have changed nothing


def _start(ctx):
    def make():
        pol, actor = ctx.policy(ctx.sac_run)
        return pol.point(actor)  # the mean action, or with a key a sample

    point = ctx.cached(("ours_resample", ctx.sac_run), make)
    seed = ctx.seed
    ps = []

    def push(obs, info, z, p):
        ps.append(p)
        still = len(ps) >= 2 and abs(ps[-1] - ps[-2]) < STILL_P
        key = jax.random.fold_in(jax.random.PRNGKey(seed), len(ps) - 1)
        return point(z, p, obs["mask"], key if still else None, depth=obs["depth"]), {"resampled": still}

    return push


register(
    Method(
        "ours_resample",
        _start,
        gated=True,
        policy="ours",
        settings=lambda cfg: {"still_p": STILL_P},
        doc="ours, but a sampled action after a push that left P where it was",
    )
)
