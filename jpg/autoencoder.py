"""The autoencoder: RGB-D + target mask (H, W, 5) to a 128-d latent and back (paper III.B).

Built of *patch layers*: a 2 x 2 stride-2 "convolution" written as space-to-depth
(reshape + transpose) followed by ``nn.Dense``, which XLA:CPU runs as one GEMM. Four
such layers down (32-64-128-256 channels), a dense layer to the latent; the decoder
mirrors it with depth-to-space (no ConvTranspose: it is 5x slower on this CPU).

Input channels, built by :func:`preprocess` from an observation:
  0-2  rgb / 255
  3    height above the floor, ``(eye_height_m - depth) / height_scale_m``
  4    the target mask (0/1)

The reconstruction loss is squared error on colour and height plus a binary
cross-entropy on the mask whose target pixels weigh ``mask_weight`` times more: the
target covers 1-3 % of the image and would otherwise be lost in the background.

Two departures from the paper, both on in the recipes (both off gives the paper's plain
autoencoder): ``align_to_target`` resamples every view so that the target's mask is at
the centre with its long axis along the rows (:mod:`jpg.view`; ``centre_on_target``
only shifts it), and ``aux_gsp_weight`` adds a grasp-success head on the latent during
training, so the latent keeps what the predictor needs.

:func:`train` is the epoch loop (checkpointed every epoch, resumable); the ``ae`` stage
of ``python -m jpg.train`` calls it. Its step runs the same network, with the modules'
parameters, in a *feature-major* layout (:func:`fm_apply`: channels x pixels x samples),
where no layer needs a transpose; inference (:func:`make_encode`, the predictor) runs the
modules.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import struct

from jpg import ckpt, plots, view
from jpg.compiled import jit_method, kept
from jpg.configs import AEConfig
from jpg.losses import focal_loss
from jpg.progress import bar as progress_bar

IN_CHANNELS = 5


# ------------------------------------------------------------------- inputs
def preprocess(rgb, depth, mask, eye_height_m: float, height_scale_m: float) -> jax.Array:
    """Observation arrays (leading batch axes allowed) to the network's (..., H, W, 5) input.

    rgb: (..., H, W, 3) uint8; depth: (..., H, W) float32 metres; mask: (..., H, W) uint8.
    """
    colour = jnp.asarray(rgb, jnp.float32) / 255.0
    height = (eye_height_m - jnp.asarray(depth, jnp.float32)) / height_scale_m
    m = jnp.asarray(mask, jnp.float32)
    return jnp.concatenate([colour, height[..., None], m[..., None]], axis=-1)


def d2(x: jax.Array, k: jax.Array) -> jax.Array:
    """Element ``k`` (0-3) of the symmetries that keep the image axes: identity, the two
    flips and the half turn, on (..., H, W, C) images (augmentation for aligned input)."""

    def flips(a, fr, fc):
        a = jnp.flip(a, -3) if fr else a
        return jnp.flip(a, -2) if fc else a

    branches = [lambda a, fr=fr, fc=fc: flips(a, fr, fc) for fr in (0, 1) for fc in (0, 1)]
    return jax.lax.switch(k, branches, x)


def d4(x: jax.Array, k: jax.Array) -> jax.Array:
    """Element ``k`` (0-7) of the square's symmetry group applied to (..., H, W, C) images."""
    branches = [
        lambda a, r=r, f=f: jnp.rot90(jnp.flip(a, -2) if f else a, r, axes=(-3, -2)) for f in (0, 1) for r in range(4)
    ]
    return jax.lax.switch(k, branches, x)


# ------------------------------------------------------------------ layers
def space_to_depth(x: jax.Array) -> jax.Array:
    """(..., H, W, C) -> (..., H/2, W/2, 4C): each 2 x 2 patch becomes one pixel."""
    *lead, h, w, c = x.shape
    x = x.reshape(*lead, h // 2, 2, w // 2, 2, c)
    x = jnp.moveaxis(x, -4, -3)  # (..., h/2, w/2, 2, 2, c)
    return x.reshape(*lead, h // 2, w // 2, 4 * c)


def depth_to_space(x: jax.Array) -> jax.Array:
    """(..., H, W, 4C) -> (..., 2H, 2W, C): the inverse of :func:`space_to_depth`."""
    *lead, h, w, c4 = x.shape
    c = c4 // 4
    x = x.reshape(*lead, h, w, 2, 2, c)
    x = jnp.moveaxis(x, -3, -4)  # (..., h, 2, w, 2, c)
    return x.reshape(*lead, 2 * h, 2 * w, c)


def patch_conv(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``nn.Dense``'s product on patches ``(B, N / 4, 4C)`` of a patch-order image ``(B, N, C)``,
    computed as a stride-4 1-D convolution of the image. The same products, summed in another
    order (latents agree to about 2e-6); on XLA:CPU at batch 1 it is faster than the
    reshape and dot (``python -m jpg.bench gsp``)."""
    if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or lhs.ndim != 3:
        raise ValueError(
            f"patch_conv is Dense's product on (B, N, 4C) patches, got {lhs.shape} and {dimension_numbers}"
        )
    b, n, c4 = lhs.shape
    image = lhs.reshape(b, 4 * n, c4 // 4)
    kernel = rhs.reshape(4, c4 // 4, rhs.shape[-1])
    return jax.lax.conv_general_dilated(
        image,
        kernel,
        (4,),
        "VALID",
        dimension_numbers=("NWC", "WIO", "NWC"),
        precision=precision,
        preferred_element_type=preferred_element_type,
    )


class Encoder(nn.Module):
    channels: tuple[int, ...]
    latent_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (B, H, W, 5), or (B, H * W, 5) in patch order (:func:`jpg.view.patch_order`:
        then each space-to-depth is a reshape, and the first layer a convolution,
        :func:`patch_conv`), -> latent (B, latent_dim). The parameters are the same."""
        for i, c in enumerate(self.channels):
            if x.ndim == 3:
                x = x.reshape(x.shape[0], x.shape[1] // 4, 4 * x.shape[2])
                dense = nn.Dense(c, dot_general=patch_conv if i == 0 else None)
            else:
                x, dense = space_to_depth(x), nn.Dense(c)
            x = nn.relu(dense(x))
        x = x.reshape(x.shape[0], -1)
        return nn.Dense(self.latent_dim)(x)


class Decoder(nn.Module):
    channels: tuple[int, ...]
    out_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        """z: (B, latent) -> (B, H, W, 5): colour and height values, the mask as a logit."""
        h, w, c_out = self.out_shape
        n = len(self.channels)
        sh, sw = h >> n, w >> n
        x = nn.relu(nn.Dense(sh * sw * self.channels[-1])(z)).reshape(z.shape[0], sh, sw, self.channels[-1])
        outs = list(reversed(self.channels[:-1])) + [c_out]
        for i, c in enumerate(outs):
            x = depth_to_space(nn.Dense(4 * c)(x))
            if i < len(outs) - 1:
                x = nn.relu(x)
        return x


class AutoEncoder(nn.Module):
    channels: tuple[int, ...]
    latent_dim: int
    image_shape: tuple[int, int]
    aux_head: bool = False

    def setup(self):
        self.encoder = Encoder(self.channels, self.latent_dim)
        self.decoder = Decoder(self.channels, (*self.image_shape, IN_CHANNELS))
        if self.aux_head:
            self.head = nn.Sequential([nn.Dense(128), nn.relu, nn.Dense(1)])

    def encode(self, x):
        return self.encoder(x)

    def __call__(self, x):
        z = self.encoder(x)
        recon = self.decoder(z)
        logit = self.head(z)[:, 0] if self.aux_head else jnp.zeros(z.shape[0])
        return recon, z, logit


def make_model(cfg: AEConfig, image_shape: tuple[int, int]) -> AutoEncoder:
    h, w = image_shape
    n = len(cfg.channels)
    if h % (1 << n) or w % (1 << n):
        raise ValueError(f"image {h} x {w} must be divisible by 2^{n} for {n} patch layers")
    return AutoEncoder(tuple(cfg.channels), cfg.latent_dim, (h, w), aux_head=cfg.aux_gsp_weight > 0)


# ------------------------------------------------------------------ training
def reconstruction_loss(
    recon: jax.Array, x: jax.Array, mask_weight: float, channel_axis: int = -1
) -> tuple[jax.Array, dict]:
    """Mean squared error on colour and height, weighted BCE on the mask (logits).
    ``channel_axis``: where the 5 channels are (-1: (..., 5) images; 0: the feature-major
    (5, N, B) layout of :func:`fm_apply`); every term is a mean over pixels either way."""

    axis = channel_axis % x.ndim

    def ch(a, start, stop=None):  # channels start:stop, or channel start alone
        if stop is None:
            return jax.lax.index_in_dim(a, start, axis, keepdims=False)
        return jax.lax.slice_in_dim(a, start, stop, axis=axis)

    colour = jnp.mean((ch(recon, 0, 3) - ch(x, 0, 3)) ** 2)
    height = jnp.mean((ch(recon, 3) - ch(x, 3)) ** 2)
    m = ch(x, 4)
    logit = ch(recon, 4)
    bce = optax.sigmoid_binary_cross_entropy(logit, m)
    mask = jnp.mean(bce * jnp.where(m > 0.5, mask_weight, 1.0))
    return colour + height + mask, {"colour_mse": colour, "height_mse": height, "mask_bce": mask}


class AEState(struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def make_optimizer(cfg: AEConfig, steps_total: int) -> optax.GradientTransformation:
    sched = optax.warmup_cosine_decay_schedule(
        0.0, cfg.learning_rate, warmup_steps=min(200, max(1, steps_total // 10)), decay_steps=max(steps_total, 2)
    )
    return optax.adamw(sched, weight_decay=cfg.weight_decay)


def init_state(cfg: AEConfig, model: AutoEncoder, tx: optax.GradientTransformation) -> AEState:
    key = jax.random.key(cfg.seed)
    h, w = model.image_shape
    # jitted: the same bits as op by op (24 of 24 leaves, default config), in a third of the
    # time, compiled once for all equal models
    params = jit_method(model, "init")(key, jnp.zeros((1, h, w, IN_CHANNELS)))["params"]
    return AEState(
        step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=jax.random.key_data(key)
    )


def make_inputs(cfg: AEConfig, eye_height_m: float, patch_order: bool = False):
    """``(rgb, depth, mask) -> x`` for the network: preprocessing, then the optional
    shift onto the target. Traceable; batched inputs (B, H, W, ...).

    ``x`` is (B, H, W, 5); with ``patch_order``, the same pixels as (B, H * W, 5) in
    :func:`jpg.view.patch_order` (for inference: the encoder then needs no transposes,
    and alignment samples straight into that order). The encoder gives the same latent.
    """

    def inputs(rgb, depth, mask):
        x = preprocess(rgb, depth, mask, eye_height_m, cfg.height_scale_m)
        h, w = x.shape[-3:-1]
        pixels = view.patch_order(h, w, len(cfg.channels)) if patch_order else None
        if cfg.align_to_target:
            return jax.vmap(lambda a: view.align_on_mask(a, cfg.align_zoom, pixels))(x)
        if cfg.centre_on_target:
            x = jax.vmap(view.centre_on_mask)(x)
        if patch_order:
            x = x.reshape(x.shape[0], h * w, x.shape[-1])[:, pixels[0] * w + pixels[1]]
        return x

    return inputs


# ------------------------------------------------------- feature-major training
# Training runs the same network on (C, N, B) arrays: channels, pixels in scale-major order
# (:func:`jpg.view.scale_major_order`), samples last. There every space-to-depth and
# depth-to-space is a reshape and every layer one plain matrix product ``W^T X``, so the
# backward pass needs no transposed copy of an activation: in image order XLA:CPU
# materialised one for every weight gradient (``X^T dY`` contracts the pixels), fused with
# the elementwise work before it and several times slower than a plain transpose. The
# parameters are the modules' own, in their layout (each kernel's rows or columns are
# permuted where it is used: a few hundred KB), so checkpoints, :func:`make_encode` and
# the predictor are unchanged; the outputs equal the modules' to float rounding
# (tests/test_autoencoder.py).
def _child_major_rows(kernel: jax.Array, c: int) -> jax.Array:
    """A patch layer's kernel rows from space-to-depth's (child, channel) order to (channel, child)."""
    return kernel.reshape(4, c, -1).transpose(1, 0, 2).reshape(4 * c, -1)


def _child_major_cols(a: jax.Array, c: int) -> jax.Array:
    """The last axis (4c) of a kernel or bias from depth-to-space's (child, channel) order to (channel, child)."""
    lead = a.shape[:-1]
    return a.reshape(*lead, 4, c).swapaxes(-1, -2).reshape(*lead, 4 * c)


def fm_layers(params, image_shape: tuple[int, int]) -> dict[str, tuple[jax.Array, jax.Array]]:
    """Every layer's ``(kernel (K, N), bias (N,))`` in the feature-major layout, by name
    (``"encoder/Dense_0"``, ...): the modules' parameters with rows or columns permuted."""
    enc, dec = params["encoder"], params["decoder"]
    levels = len(enc) - 1
    n = (image_shape[0] >> levels) * (image_shape[1] >> levels)  # pixels left after the patch layers
    out = {}
    for i in range(levels):
        k = enc[f"Dense_{i}"]["kernel"]
        out[f"encoder/Dense_{i}"] = (_child_major_rows(k, k.shape[0] // 4), enc[f"Dense_{i}"]["bias"])
    k = enc[f"Dense_{levels}"]["kernel"]  # rows in the image's (pixel, channel) order -> (channel, pixel)
    c = k.shape[0] // n
    out[f"encoder/Dense_{levels}"] = (
        k.reshape(n, c, -1).transpose(1, 0, 2).reshape(n * c, -1),
        enc[f"Dense_{levels}"]["bias"],
    )
    k, b = dec["Dense_0"]["kernel"], dec["Dense_0"]["bias"]  # columns (pixel, channel) -> (channel, pixel)
    c = k.shape[1] // n
    out["decoder/Dense_0"] = (k.reshape(-1, n, c).swapaxes(1, 2).reshape(-1, c * n), b.reshape(n, c).T.reshape(-1))
    for i in range(1, levels + 1):
        k, b = dec[f"Dense_{i}"]["kernel"], dec[f"Dense_{i}"]["bias"]
        out[f"decoder/Dense_{i}"] = (_child_major_cols(k, k.shape[1] // 4), _child_major_cols(b, k.shape[1] // 4))
    for name in ("layers_0", "layers_2") if "head" in params else ():
        out[f"head/{name}"] = (params["head"][name]["kernel"], params["head"][name]["bias"])
    return out


def fm_kernels_t(params, image_shape: tuple[int, int]) -> dict[str, jax.Array]:
    """Every feature-major kernel transposed, (N, K), by name: the update's forward
    products read these (given apart, see :func:`fm_apply`)."""
    return {name: k.T for name, (k, _) in fm_layers(params, image_shape).items()}


@jax.custom_vjp
def _product(kernel, kernel_t, x):
    """``kernel^T x`` read from ``kernel_t`` (== ``kernel.T``, given apart): both this
    product and the backward ``kernel dy`` are then plain row-major products, which XLA:CPU
    hands to its fast kernels; a transposed operand inside one program takes a path about
    1.5x slower, and XLA folds any transpose made there into the product."""
    return kernel_t @ x


def _product_fwd(kernel, kernel_t, x):
    return kernel_t @ x, (kernel, x)


def _product_bwd(res, g):
    kernel, x = res
    d_kernel_t = jax.lax.dot_general(g, x, (((1,), (1,)), ((), ())))  # (N, M) x (K, M) -> (N, K)
    return d_kernel_t.T, None, kernel @ g


_product.defvjp(_product_fwd, _product_bwd)


def fm_apply(
    params, x: jax.Array, image_shape: tuple[int, int], kernels_t: dict | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:class:`AutoEncoder`'s ``__call__`` on feature-major x (5, N, B) -> ``(recon (5, N, B)
    in scale-major order, z (latent_dim, B), logit (B,))``, the logit 0 without the
    success head. ``kernels_t``: :func:`fm_kernels_t` of the same params, computed in a
    program of its own (the training step's; the result is the same, only faster)."""
    layers = fm_layers(params, image_shape)

    def dense(name, x):
        kernel, bias = layers[name]
        y = kernel.T @ x if kernels_t is None else _product(kernel, kernels_t[name], x)
        return y + bias[:, None]

    enc_levels = len(params["encoder"]) - 1
    c, n, b = x.shape
    for i in range(enc_levels):
        x = nn.relu(dense(f"encoder/Dense_{i}", x.reshape(4 * c, (n // 4) * b)))
        c, n = x.shape[0], n // 4
    z = dense(f"encoder/Dense_{enc_levels}", x.reshape(c * n, b))
    x = nn.relu(dense("decoder/Dense_0", z))
    c = x.shape[0] // n
    for i in range(1, enc_levels + 1):
        y = dense(f"decoder/Dense_{i}", x.reshape(c, n * b))  # channel 4 c + child ...
        c, n = y.shape[0] // 4, 4 * n
        x = y.reshape(c, n * b)  # ... -> pixel child * n + pixel
        if i < enc_levels:
            x = nn.relu(x)
    recon = x.reshape(c, n, b)
    if "head" in params:
        logit = dense("head/layers_2", nn.relu(dense("head/layers_0", z)))[0]
    else:
        logit = jnp.zeros(b)
    return recon, z, logit


def make_fm_inputs(cfg: AEConfig, eye_height_m: float):
    """``(rgb, depth, mask, k=None) -> x`` (5, H * W, B): :func:`make_inputs`' view, in the
    feature-major layout, augmented by element ``k`` of :func:`d2` (aligned views) or
    :func:`d4` (others). For aligned views the flips are folded into the output pixels the
    alignment samples, which gives the same values as flipping the aligned image."""
    levels = len(cfg.channels)

    def inputs(rgb, depth, mask, k=None):
        x = preprocess(rgb, depth, mask, eye_height_m, cfg.height_scale_m)
        h, w = x.shape[-3:-1]
        rows, cols = (jnp.asarray(a) for a in view.scale_major_order(h, w, levels))
        if cfg.align_to_target:
            if k is not None:  # d2's element k flips the rows if k >= 2, the columns if k is odd
                rows, cols = jnp.where(k >> 1, h - 1 - rows, rows), jnp.where(k & 1, w - 1 - cols, cols)
            x = jax.vmap(lambda a: view.align_on_mask(a, cfg.align_zoom, (rows, cols)))(x)
        else:
            if cfg.centre_on_target:
                x = jax.vmap(view.centre_on_mask)(x)
            if k is not None:
                x = d4(x, k)
            x = x[:, rows, cols]
        return jnp.transpose(x, (2, 1, 0))

    return inputs


def make_train_step(cfg: AEConfig, model: AutoEncoder, tx: optax.GradientTransformation, eye_height_m: float):
    """A pure ``(state, rgb, depth, mask, label) -> (state, metrics)`` on a batch: three
    jitted programs (the view, the transposed kernels, the update), the network in the
    feature-major layout (:func:`fm_apply`). ``train_step.prepare``, ``.kernels_t`` and
    ``.update`` are the programs (``python -m jpg.bench ae --profile`` reads them)."""
    inputs = make_fm_inputs(cfg, eye_height_m)

    def loss_fn(params, kernels_t, x, label):
        recon, _, logit = fm_apply(params, x, model.image_shape, kernels_t)
        loss, parts = reconstruction_loss(recon, x, cfg.mask_weight, channel_axis=0)
        if cfg.aux_gsp_weight > 0:
            aux = focal_loss(logit, label).mean()
            loss = loss + cfg.aux_gsp_weight * aux
            parts["aux_focal"] = aux
        return loss, parts

    @jax.jit
    def prepare(rng, rgb, depth, mask):
        key = jax.random.wrap_key_data(rng)
        key, k_aug = jax.random.split(key)
        k = jax.random.randint(k_aug, (), 0, 4 if cfg.align_to_target else 8) if cfg.augment else None
        return inputs(rgb, depth, mask, k), jax.random.key_data(key)

    kernels_t = jax.jit(lambda params: fm_kernels_t(params, model.image_shape))

    @jax.jit
    def update(state: AEState, kernels_t, x, label, rng):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, kernels_t, x, label)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, rng=rng)
        return new, {"loss": loss, **parts}

    def train_step(state: AEState, rgb, depth, mask, label):
        # three programs: the view and the transposed kernels are built apart and come to
        # the update as arrays (in one program XLA:CPU fuses the alignment's sampling into
        # every reader of the view, in transposed order, at more than the cost of all the
        # update's products; and folds the kernels' transposes into the products)
        x, rng = prepare(state.rng, rgb, depth, mask)
        return update(state, kernels_t(state.params), x, label, rng)

    train_step.prepare, train_step.kernels_t, train_step.update = prepare, kernels_t, update
    return train_step


def make_encode(cfg: AEConfig, model: AutoEncoder, eye_height_m: float):
    """A jitted ``(params, rgb, depth, mask) -> latent (B, latent_dim)`` on batches."""
    inputs = make_inputs(cfg, eye_height_m)

    @jax.jit
    def encode(params, rgb, depth, mask):
        return model.apply({"params": params}, inputs(rgb, depth, mask), method=AutoEncoder.encode)

    return encode


def make_eval_loss(cfg: AEConfig, model: AutoEncoder, eye_height_m: float):
    """A jitted ``(params, rgb, depth, mask) -> (loss, parts)`` without augmentation (the
    training step's reconstruction loss, in its layout)."""
    inputs = make_fm_inputs(cfg, eye_height_m)

    @jax.jit
    def eval_loss(params, rgb, depth, mask):
        x = inputs(rgb, depth, mask)
        recon, _, _ = fm_apply(params, x, model.image_shape)
        return reconstruction_loss(recon, x, cfg.mask_weight, channel_axis=0)

    return eval_loss


def _mean_eval(eval_loss, params, split: dict, batch: int) -> float:
    """The mean reconstruction loss over a split, in batches."""
    tot, cnt = 0.0, 0
    for s in range(0, len(split["label"]), batch):
        sl = slice(s, s + batch)
        loss, _ = eval_loss(params, split["rgb"][sl], split["depth"][sl], split["mask"][sl])
        k = len(split["label"][sl])
        tot += float(loss) * k
        cnt += k
    return tot / max(cnt, 1)


@kept(maxsize=8)
def _trainer(cfg: AEConfig, image_shape: tuple[int, int], steps_per_epoch: int, eye_height_m: float):
    """``(model, tx, train_step, eval_loss)`` for ``cfg`` on ``steps_per_epoch`` batches of
    ``image_shape`` views, made once and reused: a second training with the same settings (a
    resumed stage, a notebook's rerun, the same seed twice) compiles nothing again. What the
    compiled functions close over is determined by the key, so they compute what freshly made
    ones would, bit for bit."""
    model = make_model(cfg, image_shape)
    tx = make_optimizer(cfg, cfg.epochs * steps_per_epoch)
    return model, tx, make_train_step(cfg, model, tx, eye_height_m), make_eval_loss(cfg, model, eye_height_m)


def train(
    cfg: AEConfig,
    train_split: dict,
    val_split: dict,
    eye_height_m: float,
    ckpt_dir,
    progress: bool = True,
) -> tuple[Any, list[dict]]:
    """Train the autoencoder; return ``(params, history)``.

    ``train_split``/``val_split``: ``{"rgb" (N, H, W, 3) uint8, "depth" (N, H, W) float32,
    "mask" (N, H, W) uint8, "label" (N,)}`` (:func:`jpg.data.load`). The state is
    checkpointed into ``ckpt_dir`` after every epoch; a run that finds a checkpoint there
    continues after its epoch and ends with the same parameters as an uninterrupted one
    (the batch order of an epoch depends only on ``cfg.seed`` and the epoch). ``history``
    holds ``{"epoch", "train_loss", "val_loss"}`` per epoch.
    """
    n = len(train_split["label"])
    if n < cfg.batch_size:
        raise ValueError(f"ae: the train split has {n} attempts, fewer than ae.batch_size = {cfg.batch_size}")
    steps_per_epoch = n // cfg.batch_size
    model, tx, step, eval_loss = _trainer(cfg, tuple(train_split["mask"].shape[1:3]), steps_per_epoch, eye_height_m)
    state = init_state(cfg, model, tx)
    start_epoch, history = 0, []
    if ckpt.latest_step(ckpt_dir) is not None:
        state = ckpt.restore(ckpt_dir, template={"state": state})["state"]
        meta = ckpt.metadata(ckpt_dir)["user"]
        start_epoch, history = meta["epoch"] + 1, meta["history"]
    bar = progress_bar(
        total=cfg.epochs * steps_per_epoch,
        initial=start_epoch * steps_per_epoch,
        desc="ae: steps",
        progress=progress,
        unit="step",
    )
    t = train_split
    for epoch in range(start_epoch, cfg.epochs):
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n)
        losses = []
        for b in range(steps_per_epoch):
            idx = np.sort(order[b * cfg.batch_size : (b + 1) * cfg.batch_size])
            state, m = step(state, t["rgb"][idx], t["depth"][idx], t["mask"][idx], t["label"][idx])
            losses.append(m["loss"])
            bar.update(1)
        train_loss = float(jnp.mean(jnp.stack(losses)))
        has_val = len(val_split["label"]) > 0
        val_loss = _mean_eval(eval_loss, state.params, val_split, cfg.batch_size) if has_val else float("nan")
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        ckpt.save(ckpt_dir, epoch, {"state": state}, {"epoch": epoch, "history": history}, keep=2)
    bar.close()
    return jax.device_get(state.params), history


def plot_loss(history: list[dict], path) -> None:
    """Train and validation reconstruction loss per epoch, as a PNG."""
    fig, ax = plots.subplots(figsize=(6, 4))
    ax.plot([h["epoch"] + 1 for h in history], [h["train_loss"] for h in history], label="train")
    ax.plot([h["epoch"] + 1 for h in history], [h["val_loss"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("reconstruction loss")
    ax.set_yscale("log")
    ax.set_title("Autoencoder")
    ax.grid(alpha=0.3)
    ax.legend()
    plots.save(fig, path)
