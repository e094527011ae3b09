"""Push foresight, a method outside the package: ``foresight``.

A push-outcome model learnt from pushes already made: an ensemble of small MLPs on the
SAC observation (the standardised latent z and P) and a push point in the aligned view's
frame, predicting P after the push (a target pushed out of the workspace counts as P 0).
Gated like ours: while P < tau it scores ``CANDIDATES`` points drawn uniformly in the push
box (from the scene seed and the push's index) and the height heuristic's point, and
pushes where the ensemble's mean predicted P is highest. It has no trained policy, so one
run serves every training seed. Jitted and batched in latent space: a decision is one call.

Train the model on the replay buffers of a workdir's SAC runs of ours (``ckpt/sac/ours*``),
then compare on validation scenes:

    python experiments/foresight.py train --workdir RUN --out MODEL_DIR
    JPG_FORESIGHT_MODEL=MODEL_DIR python -m jpg.evaluate --workdir RUN \\
        --plugin experiments/foresight.py --methods ours,foresight --tau 0.8

The model's folder is named by ``JPG_FORESIGHT_MODEL`` (the evaluation's workers inherit
it); its sha256 is among the method's settings, so another model reruns the episodes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jpg import ckpt, view
from jpg.eval.methods import Method, register
from jpg.heuristic import heuristic_point

MODEL_ENV = "JPG_FORESIGHT_MODEL"
CANDIDATES = 128
MEMBERS = 4
HIDDEN = (256, 256)


class Outcome(nn.Module):
    """``(obs (..., 129), point (..., 3)) -> logit of P after the push``."""

    hidden: tuple[int, ...] = HIDDEN

    @nn.compact
    def __call__(self, obs, point):
        x = jnp.concatenate([obs, point], axis=-1)
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(1)(x)[..., 0]


def _ensemble_logits(params, obs, point):
    return jax.vmap(lambda p: Outcome().apply(p, obs, point))(params)  # (members, ...)


# ------------------------------------------------------------------ the data and the training
def _p_column(sac_ckpt: Path, width: int) -> int:
    """Where P is in the stored observations (``width`` numbers) of a SAC run of ours: right
    after the latent; a policy that sees more of the image has that after P."""
    cfg = ckpt.metadata(sac_ckpt)["user"]["config"]
    return width - 1 - cfg.get("heights", 0) ** 2 - (2 if cfg.get("position", False) else 0)


def load_pushes(workdir: Path, tau: float) -> dict:
    """Every push stored in the replay buffers of ``workdir``'s SAC runs of ours: ``obs``,
    ``point`` (the policy's frame), ``p_after`` (0 where the push sent the target out of the
    workspace: an episode that ended with P below ``tau``, the training's own end), ``run``."""
    runs = sorted(p for p in (workdir / "ckpt" / "sac").glob("ours*") if ckpt.latest_step(p) is not None)
    if not runs:
        raise FileNotFoundError(f"{workdir}: no SAC run of ours with a checkpoint under ckpt/sac/")
    out = {"obs": [], "point": [], "p_after": [], "run": []}
    for i, folder in enumerate(runs):
        buf = ckpt.restore(folder)["carry"]["buf"]
        n = int(buf["size"])
        d = {k: np.asarray(v)[:n] for k, v in buf["data"].items()}
        p2 = d["next_obs"][:, _p_column(folder, d["next_obs"].shape[1])]
        lost = (d["done"] > 0.5) & (p2 < tau)
        out["obs"].append(d["obs"])
        out["point"].append(d["action"])
        out["p_after"].append(np.where(lost, 0.0, p2).astype(np.float32))
        out["run"].append(np.full(n, i))
    return {k: np.concatenate(v) for k, v in out.items()}


def train(data: dict, seed: int = 0, epochs: int = 40, batch: int = 256, lr: float = 1e-3) -> tuple[dict, dict]:
    """An ensemble fitted by cross-entropy to P after the push (soft labels), each member on
    its own bootstrap of nine tenths of the pushes; the last tenth is held out. Returns
    ``(params, report)``: held-out error of P after the push against keeping P as it was,
    and how well the predicted change in P ranks the real one (Spearman)."""
    n = len(data["p_after"])
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    held, fit = order[: n // 10], order[n // 10 :]
    obs, point, y = (jnp.asarray(data[k]) for k in ("obs", "point", "p_after"))
    model = Outcome()
    keys = jax.random.split(jax.random.PRNGKey(seed), MEMBERS)
    params = jax.vmap(lambda k: model.init(k, obs[:1], point[:1]))(keys)
    opt = optax.adamw(lr, weight_decay=1e-4)
    state = opt.init(params)

    def loss(params, idx):  # idx (members, batch)
        logits = jax.vmap(lambda p, i: model.apply(p, obs[i], point[i]))(params, idx)
        return optax.sigmoid_binary_cross_entropy(logits, y[idx]).mean()

    @jax.jit
    def step(params, state, idx):
        g = jax.grad(loss)(params, idx)
        updates, state = opt.update(g, state, params)
        return optax.apply_updates(params, updates), state

    boots = [rng.choice(fit, len(fit)) for _ in range(MEMBERS)]
    for _ in range(epochs):
        perms = [rng.permutation(b) for b in boots]
        for s in range(0, len(fit) - batch + 1, batch):
            params, state = step(params, state, jnp.asarray(np.stack([p[s : s + batch] for p in perms])))
    pred = np.asarray(jax.nn.sigmoid(_ensemble_logits(params, obs[held], point[held])).mean(0))
    p0 = np.asarray(obs[held][:, -1])
    truth = np.asarray(y[held])

    def ranks(x):
        return np.argsort(np.argsort(x)).astype(float)

    report = {
        "pushes": int(n),
        "held_out": int(len(held)),
        "mse": float(np.mean((pred - truth) ** 2)),
        "mse_keep_p": float(np.mean((p0 - truth) ** 2)),
        "spearman_dp": float(np.corrcoef(ranks(pred - p0), ranks(truth - p0))[0, 1]),
    }
    return params, report


def save(folder: Path, params, z_mean, z_std, report: dict) -> None:
    tree = {"params": jax.device_get(params), "z_mean": np.asarray(z_mean), "z_std": np.asarray(z_std)}
    ckpt.save(folder, 0, tree, {"members": MEMBERS, "hidden": list(HIDDEN), "report": report}, keep=1)


# ------------------------------------------------------------------ the method
def _model_folder() -> Path:
    where = os.environ.get(MODEL_ENV)
    if not where:
        raise RuntimeError(f"the foresight method needs its model: set {MODEL_ENV} to the folder `train` wrote")
    return Path(where)


def _scorer():
    tree = ckpt.restore(_model_folder())
    params, z_mean, z_std = tree["params"], jnp.asarray(tree["z_mean"]), jnp.asarray(tree["z_std"])

    @jax.jit
    def score(z, p, mask, points_world):
        theta = view.mask_frame(mask)[2]
        obs = jnp.concatenate([(z - z_mean) / z_std, jnp.asarray(p, jnp.float32)[None]])
        pts = view.world_to_aligned(points_world, theta)
        obs_b = jnp.broadcast_to(obs, (pts.shape[0], obs.shape[0]))
        return jax.nn.sigmoid(_ensemble_logits(params, obs_b, pts)).mean(0)

    return score


def _start(ctx):
    score = ctx.cached(("foresight", str(_model_folder())), _scorer)
    below, seed, scene = ctx.eval.heuristic_below_top_m, ctx.seed, ctx.scene
    pushes = [0]

    def push(obs, info, z, p):
        rng = np.random.default_rng([seed, 23, pushes[0]])
        pushes[0] += 1
        cands = rng.uniform(-1.0, 1.0, (CANDIDATES, 3)).astype(np.float32)
        cands = np.concatenate([cands, heuristic_point(obs, info, scene, below)[None]]).astype(np.float32)
        pred = np.asarray(score(np.asarray(z), float(p), obs["mask"], cands))
        best = int(np.argmax(pred))
        return cands[best], {"predicted_p": float(pred[best]), "heuristic_chosen": best == CANDIDATES}

    return push


def _settings(cfg) -> dict:
    folder = os.environ.get(MODEL_ENV)
    sha = ckpt.metadata(folder)["sha256"] if folder else None
    return {"foresight_model": sha, "candidates": CANDIDATES, "heuristic_below_top_m": cfg.heuristic_below_top_m}


register(
    Method(
        "foresight",
        _start,
        gated=True,
        settings=_settings,
        doc="the push a learnt push-outcome model scores best of 128 uniform points and the heuristic's, gated",
    )
)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Train the foresight method's push-outcome model.")
    ap.add_argument("command", choices=["train"])
    ap.add_argument("--workdir", type=Path, required=True, help="a run whose ckpt/sac/ours* hold replay buffers")
    ap.add_argument("--out", type=Path, required=True, help="the model's folder (JPG_FORESIGHT_MODEL)")
    ap.add_argument("--tau", type=float, default=0.8, help="the P at which the SAC runs' episodes ended")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    with np.load(args.workdir / "gsp" / "latent_norm.npz") as f:
        z_mean, z_std = f["mean"], f["std"]
    data = load_pushes(args.workdir, args.tau)
    params, report = train(data, args.seed)
    save(args.out, params, z_mean, z_std, report)
    print(
        f"{report['pushes']} pushes; held out {report['held_out']}: MSE of P after {report['mse']:.4f} "
        f"(keeping P: {report['mse_keep_p']:.4f}); Spearman of the predicted change {report['spearman_dp']:.3f}"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
