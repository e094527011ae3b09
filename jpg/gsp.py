"""The grasp-success predictor (GSP): an MLP from the 128-d latent to P(success) (paper III.D.1).

ReLU hidden layers and a sigmoid output (the network returns the logit; the sigmoid
is applied by the caller), trained with focal loss by AdamW under a warmup-cosine
learning rate, with early stopping on validation AUC. The training loop is the only
impure part: it loops over epochs, keeps the best parameters, and records the curves
(accuracy per epoch on train and validation: the paper's Fig. 3).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import struct

from jpg import metrics, plots
from jpg.compiled import kept
from jpg.configs import GSPConfig
from jpg.losses import make_loss
from jpg.progress import bar as progress_bar


class GSP(nn.Module):
    hidden: tuple[int, ...]
    dropout: float = 0.0

    @nn.compact
    def __call__(self, z: jax.Array, train: bool = False) -> jax.Array:
        """z: (B, latent) -> logits (B,)."""
        x = z
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
            if self.dropout > 0:
                x = nn.Dropout(self.dropout, deterministic=not train)(x)
        return nn.Dense(1)(x)[:, 0]


class GSPState(struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def make_model(cfg: GSPConfig) -> GSP:
    return GSP(tuple(cfg.hidden), cfg.dropout)


def make_optimizer(cfg: GSPConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    total = max(cfg.epochs * steps_per_epoch, 2)
    warm = min(cfg.warmup_epochs * steps_per_epoch, total - 1)
    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, warmup_steps=max(warm, 1), decay_steps=total)
    return optax.adamw(sched, weight_decay=cfg.weight_decay)


def loss_for(cfg: GSPConfig, labels: np.ndarray):
    """The per-example loss of ``cfg`` (class weight from ``labels`` when asked)."""
    return _loss_at(cfg, _success_rate(labels))


def _success_rate(labels: np.ndarray) -> float:
    return float(np.mean(labels)) if len(labels) else 0.5


def _loss_at(cfg: GSPConfig, pos: float):
    """:func:`loss_for` labels whose success rate is ``pos``."""
    pos_weight = cfg.pos_weight or ((1 - pos) / max(pos, 1e-6))
    return make_loss(
        cfg.loss, alpha=cfg.focal_alpha, gamma=cfg.focal_gamma, pos_weight=pos_weight, smoothing=cfg.smoothing
    )


def make_train_epoch(model: GSP, tx: optax.GradientTransformation, loss_fn, batch_size: int):
    """A jitted ``(state, z, y) -> (state, mean loss)``: one shuffled epoch as a ``lax.scan``.

    z: (N, latent) float32, y: (N,) labels; the last partial batch is dropped.
    """

    def batch_loss(params, z, y, key):
        logits = model.apply({"params": params}, z, train=True, rngs={"dropout": key})
        return loss_fn(logits, y).mean()

    @jax.jit
    def train_epoch(state: GSPState, z, y):
        key = jax.random.wrap_key_data(state.rng)
        key, k_perm, k_drop = jax.random.split(key, 3)
        n = (z.shape[0] // batch_size) * batch_size
        perm = jax.random.permutation(k_perm, z.shape[0])[:n].reshape(-1, batch_size)
        drop_keys = jax.random.split(k_drop, perm.shape[0])

        def body(carry, inp):
            params, opt_state = carry
            idx, k = inp
            loss, grads = jax.value_and_grad(batch_loss)(params, z[idx], y[idx], k)
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(body, (state.params, state.opt_state), (perm, drop_keys))
        new = state.replace(
            step=state.step + perm.shape[0], params=params, opt_state=opt_state, rng=jax.random.key_data(key)
        )
        return new, losses.mean()

    return train_epoch


def make_predict(model: GSP):
    """A jitted ``(params, z) -> P(success)`` (B,), uncalibrated."""

    @jax.jit
    def predict(params, z):
        return jax.nn.sigmoid(model.apply({"params": params}, z))

    return predict


def make_logits(model: GSP):
    """A jitted ``(params, z) -> logits`` (B,)."""
    return jax.jit(lambda params, z: model.apply({"params": params}, z))


def plot_reliability(labels, before, after, path, title: str) -> None:
    """Reliability diagram (observed success rate per bin of P) before and after calibration."""
    fig, ax = plots.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="perfectly calibrated")
    for probs, name in ((before, "before"), (after, "after")):
        conf, acc, count = (np.asarray(v) for v in metrics.reliability(labels, probs))
        keep = count > 0
        ece = float(metrics.expected_calibration_error(labels, probs))
        ax.plot(conf[keep], acc[keep], "o-", label=f"{name} calibration (ECE {ece:.3f})")
    ax.set_xlabel("predicted P (bin mean)")
    ax.set_ylabel("observed grasp success")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    plots.save(fig, path)


def _trainer(cfg: GSPConfig, steps_per_epoch: int, y_train: np.ndarray):
    """``(model, tx, train_epoch, predict)`` for ``cfg`` on ``steps_per_epoch`` batches, made
    once and reused (:func:`_made_trainer`): a second training with the same settings (the
    cross-fitted halves of :mod:`jpg.ablation`, a notebook's reruns) compiles nothing again.
    Everything the compiled functions close over is determined by the key (the class weight
    by the labels' success rate), so they compute what freshly made ones would, bit for bit."""
    return _made_trainer(cfg, steps_per_epoch, _success_rate(y_train))


@kept(maxsize=32)
def _made_trainer(cfg: GSPConfig, steps_per_epoch: int, success_rate: float):
    model = make_model(cfg)
    tx = make_optimizer(cfg, steps_per_epoch)
    return model, tx, make_train_epoch(model, tx, _loss_at(cfg, success_rate), cfg.batch_size), make_predict(model)


def init_state(cfg: GSPConfig, model: GSP, tx, latent_dim: int) -> GSPState:
    key = jax.random.key(cfg.seed)
    k_init, k_run = jax.random.split(key)
    params = model.init(k_init, jnp.zeros((1, latent_dim)))["params"]
    return GSPState(
        step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=jax.random.key_data(k_run)
    )


def train(
    cfg: GSPConfig,
    z_train: np.ndarray,
    y_train: np.ndarray,
    z_val: np.ndarray,
    y_val: np.ndarray,
    progress: bool = True,
    on_epoch=None,
) -> tuple[Any, dict]:
    """Train the GSP on latents; return (best params by validation AUC, history).

    history: per-epoch lists ``train_loss``, ``train_accuracy``, ``val_accuracy``,
    ``val_auc``, ``val_f1``, and ``best_epoch``. ``on_epoch(epoch, state, history)`` is
    called after every epoch (for checkpoints).
    """
    if len(z_val) == 0:
        raise ValueError("need a validation split for early stopping; got 0 validation latents")
    if len(z_train) < cfg.batch_size:
        raise ValueError(f"need at least batch_size = {cfg.batch_size} training latents, got {len(z_train)}")
    steps_per_epoch = len(z_train) // cfg.batch_size
    model, tx, train_epoch, predict = _trainer(cfg, steps_per_epoch, y_train)
    state = init_state(cfg, model, tx, z_train.shape[1])
    zt, yt = jnp.asarray(z_train, jnp.float32), jnp.asarray(y_train, jnp.float32)
    zv, yv = jnp.asarray(z_val, jnp.float32), jnp.asarray(y_val)
    hist: dict[str, Any] = {k: [] for k in ("train_loss", "train_accuracy", "val_accuracy", "val_auc", "val_f1")}
    best, best_auc, best_epoch, stale = state.params, -1.0, -1, 0
    bar = progress_bar(range(cfg.epochs), desc="gsp: epochs", progress=progress)
    for epoch in bar:
        state, loss = train_epoch(state, zt, yt)
        if not np.isfinite(float(loss)):
            raise FloatingPointError(
                f"the GSP's training loss is {float(loss)} after epoch {epoch + 1} (loss {cfg.loss!r}, "
                f"focal_gamma {cfg.focal_gamma}, learning_rate {cfg.learning_rate}); "
                f"non-finite latents: {int((~np.isfinite(z_train)).any(axis=1).sum())} of {len(z_train)}"
            )
        p_train = predict(state.params, zt)
        p_val = predict(state.params, zv)
        auc = float(metrics.auc_roc(yv, p_val))
        hist["train_loss"].append(float(loss))
        hist["train_accuracy"].append(float(metrics.accuracy(yt, p_train)))
        hist["val_accuracy"].append(float(metrics.accuracy(yv, p_val)))
        hist["val_auc"].append(auc)
        hist["val_f1"].append(float(metrics.f1(yv, p_val)))
        bar.set_postfix(loss=f"{float(loss):.4f}", val_auc=f"{auc:.3f}")
        score = auc if auc == auc else 0.0  # NaN: one class in validation, nothing to rank
        if score > best_auc:
            best, best_auc, best_epoch, stale = state.params, score, epoch, 0
        else:
            stale += 1
        hist["best_epoch"] = best_epoch
        if on_epoch is not None:
            on_epoch(epoch, state, hist)
        if stale >= cfg.patience:
            break
    return best, hist


def plot_curves(history: dict, path, title: str = "GSP accuracy during training") -> None:
    """Accuracy per epoch, train and validation (the paper's Fig. 3), as a PNG."""
    fig, ax = plots.subplots(figsize=(6, 4))
    epochs = np.arange(1, len(history["train_accuracy"]) + 1)
    ax.plot(epochs, history["train_accuracy"], label="train accuracy")
    ax.plot(epochs, history["val_accuracy"], label="validation accuracy")
    ax.plot(epochs, history["val_auc"], "--", label="validation AUC")
    if history.get("best_epoch", -1) >= 0:
        ax.axvline(history["best_epoch"] + 1, color="grey", lw=0.8, ls=":", label="best (early stopping)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("accuracy / AUC")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    plots.save(fig, path)
