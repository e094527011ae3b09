#!/usr/bin/env python
"""The project's PyTorch reference: our grasp-success predictor and autoencoder training step,
built in PyTorch eager (2 threads) as jpg builds them in JAX, timed as ``python -m jpg.bench``
times ours. Prints one JSON object (its last line; progress goes to stderr), which
``python -m jpg.bench gsp ae --torch PYTHON`` reads (:mod:`jpg.bench.reference`).

torch is not a dependency of jpg, and this script imports nothing of jpg (jpg never imports
torch): it runs under the python of a venv of its own, for example

    python3 -m venv ~/.cache/jpg-torchref && ~/.cache/jpg-torchref/bin/pip install torch numpy
    ~/.cache/jpg-torchref/bin/python jpg/bench/torch_reference.py [--repeats 30] [--threads 2]

What it builds, at the defaults the benchmarks use (``AEConfig()``, ``GSPConfig()``,
``random_predictor``'s; tests/test_bench.py checks the constants below against them): the
encoder's four *patch layers* (2 x 2, stride-2 convolutions: jpg's space-to-depth and dense
layer) of 32-64-128-256 channels on 64 x 64 x 5 input and its dense layer to the 128-d
latent; the decoder (a dense layer to 4 x 4 x 256, then four 1 x 1 convolutions to 4C, each
with a pixel shuffle: jpg's dense layer and depth-to-space, the same products and biases)
of 128-64-32-5 channels; the autoencoder's success head (128, 1); the GSP, 128-256-256-1
(dropout 0.1, off at inference), and its sigmoid.

What it times, as jpg.bench does (the same call counts for the same ``--repeats``, medians
of single calls): ``gsp_latency_b1``, one observation as the env gives it (numpy uint8 rgb,
float32 depth, uint8 mask) through what ``jpg.load_gsp``'s predictor does (the input
checks, preprocessing, the alignment on the target's mask with ``grid_sample``, encoder,
GSP, sigmoid, 0 without target pixels, a Python float) under ``inference_mode``;
``gsp_latency_b1_spaced``, the same 5 ms apart; ``gsp_network_b1``, the encoder and GSP
alone on a prepared input; ``gsp_throughput_b256``, the predictor on 256 observations;
``train_b128``, one step of the ``ae`` stage (``jpg.autoencoder.make_train_step``):
preprocessing, alignment and a random flip without gradient, encoder, decoder and head,
the losses (squared error on colour and height, the mask's cross-entropy weighted 20 on
target pixels, the head's focal loss weighted 3), backward, AdamW under a warmup-cosine rate.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time

# jpg's defaults (tests/test_bench.py compares them with jpg's own)
IMAGE = (64, 64)
IN_CHANNELS = 5  # rgb / 255, height above the floor, the target mask
CHANNELS = (32, 64, 128, 256)
LATENT = 128
AUX_HIDDEN = 128  # the autoencoder's success head
GSP_HIDDEN = (256, 256)
GSP_DROPOUT = 0.1
EYE_HEIGHT_M = 0.6  # random_predictor's camera; the benchmarks' fake depth lies in [0.5, 0.6)
DEPTH_RANGE_M = (0.0, 0.65)
HEIGHT_SCALE_M = 0.1
ALIGN_ZOOM = 1.5
MASK_WEIGHT = 20.0
AUX_GSP_WEIGHT = 3.0
FOCAL_ALPHA, FOCAL_GAMMA = 0.5, 2.0
LEARNING_RATE, WEIGHT_DECAY = 1e-3, 1e-4
TRAIN_BATCH = 128
TRAIN_STEPS_TOTAL = 1000  # the schedule's length, as jpg.bench's ae benchmark makes it
SPACED_MS = 5.0  # jpg.bench.SPACED_MS


def build(torch):
    """``(encoder, decoder, aux_head, gsp)`` as ``torch.nn`` modules, seeded."""
    nn = torch.nn
    torch.manual_seed(0)
    layers, c_in = [], IN_CHANNELS
    for c in CHANNELS:
        layers += [nn.Conv2d(c_in, c, kernel_size=2, stride=2), nn.ReLU()]
        c_in = c
    side_h, side_w = IMAGE[0] >> len(CHANNELS), IMAGE[1] >> len(CHANNELS)
    encoder = nn.Sequential(*layers, nn.Flatten(), nn.Linear(side_h * side_w * CHANNELS[-1], LATENT))
    layers = [
        nn.Linear(LATENT, side_h * side_w * CHANNELS[-1]),
        nn.ReLU(),
        nn.Unflatten(1, (CHANNELS[-1], side_h, side_w)),
    ]
    outs = [*reversed(CHANNELS[:-1]), IN_CHANNELS]
    c_in = CHANNELS[-1]
    for i, c in enumerate(outs):  # jpg: Dense(4C), then depth-to-space (a bias per sub-pixel, as here)
        layers += [nn.Conv2d(c_in, 4 * c, kernel_size=1), nn.PixelShuffle(2)]
        if i < len(outs) - 1:
            layers.append(nn.ReLU())
        c_in = c
    decoder = nn.Sequential(*layers)
    aux_head = nn.Sequential(nn.Linear(LATENT, AUX_HIDDEN), nn.ReLU(), nn.Linear(AUX_HIDDEN, 1))
    layers, c_in = [], LATENT
    for h in GSP_HIDDEN:
        layers += [nn.Linear(c_in, h), nn.ReLU(), nn.Dropout(GSP_DROPOUT)]
        c_in = h
    gsp = nn.Sequential(*layers, nn.Linear(c_in, 1))
    return encoder, decoder, aux_head, gsp


def make_inputs(torch):
    """``(rgb, depth, mask) -> x`` (B, 5, H, W): jpg.autoencoder.make_inputs with alignment."""
    F = torch.nn.functional
    h, w = IMAGE
    rows = torch.arange(h, dtype=torch.float32).view(1, h, 1)
    cols = torch.arange(w, dtype=torch.float32).view(1, 1, w)
    out_r = (rows - (h - 1) / 2) / ALIGN_ZOOM
    out_c = (cols - (w - 1) / 2) / ALIGN_ZOOM

    def inputs(rgb, depth, mask):
        colour = rgb.permute(0, 3, 1, 2).float() / 255.0
        height = (EYE_HEIGHT_M - depth) / HEIGHT_SCALE_M
        m = mask.float()
        x = torch.cat([colour, height[:, None], m[:, None]], dim=1)
        # jpg.view.mask_frame: the centroid and the long axis' angle; an empty mask: centre, 0
        total = m.sum((1, 2))
        has = total > 0
        tot = total.clamp_min(1e-6)
        cy = torch.where(has, (m * rows).sum((1, 2)) / tot, torch.full_like(total, (h - 1) / 2))
        cx = torch.where(has, (m * cols).sum((1, 2)) / tot, torch.full_like(total, (w - 1) / 2))
        dr, dc = rows - cy.view(-1, 1, 1), cols - cx.view(-1, 1, 1)
        vyy = (m * dr**2).sum((1, 2)) / tot
        vxx = (m * dc**2).sum((1, 2)) / tot
        vxy = (m * dr * dc).sum((1, 2)) / tot
        theta = torch.where(has, 0.5 * torch.atan2(2 * vxy, vxx - vyy), torch.zeros_like(total))
        cos, sin = torch.cos(theta).view(-1, 1, 1), torch.sin(theta).view(-1, 1, 1)
        # jpg.view.align_on_mask: output pixel -> input pixel, bilinear, zeros outside
        src_c = cx.view(-1, 1, 1) + out_c * cos - out_r * sin
        src_r = cy.view(-1, 1, 1) + out_c * sin + out_r * cos
        grid = torch.stack([src_c * (2 / (w - 1)) - 1, src_r * (2 / (h - 1)) - 1], dim=-1)
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)

    return inputs


class Predictor:
    """P(success) from an observation, as ``jpg.load_gsp``'s predictor computes it."""

    def __init__(self, torch, np, encoder, gsp):
        self.torch, self.np = torch, np
        self.encoder, self.gsp = encoder.eval(), gsp.eval()
        self.inputs = make_inputs(torch)
        self.lo, self.hi = DEPTH_RANGE_M[0] - 1e-3, DEPTH_RANGE_M[1] + 1e-3

    def _check(self, rgb, depth, mask) -> bool:
        np = self.np
        h, w = IMAGE
        for name, a, dtype, tail in (
            ("rgb", rgb, np.uint8, (h, w, 3)),
            ("depth", depth, np.float32, (h, w)),
            ("mask", mask, np.uint8, (h, w)),
        ):
            if not isinstance(a, np.ndarray) or a.dtype != dtype:
                raise TypeError(f"{name} must be a numpy array of {np.dtype(dtype).name}")
            if a.shape[-len(tail) :] != tail or a.ndim not in (len(tail), len(tail) + 1):
                raise ValueError(f"{name} must have shape {tail} or (B, ...), got {a.shape}")
        if not rgb.shape[:-3] == depth.shape[:-2] == mask.shape[:-2]:
            raise ValueError("rgb, depth and mask must share their batch shape")
        if not (self.lo <= depth.min() and depth.max() <= self.hi):
            raise ValueError("depth must be finite and lie in the camera's range")
        if mask.max() > 1:
            raise ValueError("mask must hold only 0 and 1")
        return rgb.ndim == 3

    def __call__(self, rgb, depth, mask):
        torch = self.torch
        single = self._check(rgb, depth, mask)
        if single:
            rgb, depth, mask = rgb[None], depth[None], mask[None]
        with torch.inference_mode():
            m = torch.from_numpy(mask)
            x = self.inputs(torch.from_numpy(rgb), torch.from_numpy(depth), m)
            p = torch.sigmoid(self.gsp(self.encoder(x))[:, 0])
            p = torch.where(m.flatten(1).amax(1) > 0, p, torch.zeros_like(p))  # no target in view: 0
        return float(p[0]) if single else p.numpy()


def make_train_step(torch, encoder, decoder, aux_head):
    """``(rgb, depth, mask, label) -> loss``: one step of jpg's autoencoder training."""
    F = torch.nn.functional
    modules = torch.nn.ModuleList([encoder, decoder, aux_head]).train()
    opt = torch.optim.AdamW(modules.parameters(), lr=LEARNING_RATE, weight_decay=WEIGHT_DECAY)
    warmup = min(200, max(1, TRAIN_STEPS_TOTAL // 10))

    def lr_factor(step):  # optax.warmup_cosine_decay_schedule(0, lr, warmup, total)
        if step < warmup:
            return step / warmup
        return 0.5 * (
            1 + math.cos(math.pi * min(step - warmup, TRAIN_STEPS_TOTAL - warmup) / (TRAIN_STEPS_TOTAL - warmup))
        )

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    inputs = make_inputs(torch)
    gen = torch.Generator().manual_seed(0)

    def focal(logit, y):  # jpg.losses.focal_loss, gamma >= 1
        log_p, log_not_p = F.logsigmoid(logit), F.logsigmoid(-logit)
        log_pt = y * log_p + (1 - y) * log_not_p
        alpha_t = y * FOCAL_ALPHA + (1 - y) * (1 - FOCAL_ALPHA)
        return -alpha_t * (1 - log_pt.exp()) ** FOCAL_GAMMA * log_pt

    def step(rgb, depth, mask, label):
        with torch.no_grad():
            x = inputs(rgb, depth, mask)
            k = int(torch.randint(0, 4, (), generator=gen))  # jpg.autoencoder.d2: the flips of the view
            dims = [d for d, on in ((2, k & 2), (3, k & 1)) if on]
            if dims:
                x = torch.flip(x, dims)
        opt.zero_grad(set_to_none=True)
        z = encoder(x)
        recon, logit = decoder(z), aux_head(z)[:, 0]
        colour = F.mse_loss(recon[:, :3], x[:, :3])
        height = F.mse_loss(recon[:, 3], x[:, 3])
        m = x[:, 4]
        bce = F.binary_cross_entropy_with_logits(recon[:, 4], m, reduction="none")
        mask_loss = (bce * torch.where(m > 0.5, MASK_WEIGHT, 1.0)).mean()
        loss = colour + height + mask_loss + AUX_GSP_WEIGHT * focal(logit, label).mean()
        loss.backward()
        opt.step()
        sched.step()
        return loss.item()

    return step


def fake_batch(np, n: int, seed: int = 0):
    """Random observations as jpg.bench makes them (``jpg.bench.common._fake_batch``)."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, *IMAGE, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.6, (n, *IMAGE)).astype(np.float32)
    mask = (rng.random((n, *IMAGE)) < 0.02).astype(np.uint8)
    return rgb, depth, mask, rng.integers(0, 2, n).astype(np.float32)


def median_ms(fn, calls: int, gap_ms: float = 0.0) -> float:
    """The median of ``calls`` single calls ``fn(i)``, in ms (``gap_ms`` asleep before each)."""
    times = []
    for i in range(calls):
        if gap_ms:
            time.sleep(gap_ms / 1000)
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30, help="as jpg.bench's --repeats: how many calls are timed")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    encoder, decoder, aux_head, gsp = build(torch)
    r = args.repeats
    out = {
        "bench": "jpg.bench.torch_reference",
        "torch": torch.__version__,
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "repeats": r,
        "params": {
            name: n_params(m)
            for name, m in (("encoder", encoder), ("decoder", decoder), ("aux_head", aux_head), ("gsp", gsp))
        },
    }
    rgb, depth, mask, label = fake_batch(np, 256)

    print("torch_reference: the predictor, one observation ...", file=sys.stderr)
    pred = Predictor(torch, np, encoder, gsp)
    pred(rgb, depth, mask)
    for i in range(20):
        pred(rgb[i], depth[i], mask[i])
    one = median_ms(lambda i: pred(rgb[i % 256], depth[i % 256], mask[i % 256]), max(r * 10, 100))
    spaced = median_ms(lambda i: pred(rgb[i % 256], depth[i % 256], mask[i % 256]), max(r * 3, 30), SPACED_MS)
    out["gsp_latency_b1"] = {"ms": round(one, 4)}
    out["gsp_latency_b1_spaced"] = {"ms": round(spaced, 4)}
    with torch.inference_mode():
        x1 = pred.inputs(torch.from_numpy(rgb[:1]), torch.from_numpy(depth[:1]), torch.from_numpy(mask[:1]))
        for _ in range(20):
            gsp(encoder(x1))
        net = median_ms(lambda i: torch.sigmoid(gsp(encoder(x1))[:, 0]), max(r * 10, 100))
    out["gsp_network_b1"] = {"ms": round(net, 4)}

    print("torch_reference: the predictor, batch 256 ...", file=sys.stderr)
    batch = median_ms(lambda i: pred(rgb, depth, mask), max(r // 3, 5))
    out["gsp_throughput_b256"] = {"ms_per_batch": round(batch, 3), "images_per_s": round(256 / batch * 1000, 1)}

    print("torch_reference: autoencoder training, batch 128 ...", file=sys.stderr)
    step = make_train_step(torch, encoder, decoder, aux_head)
    t = [torch.from_numpy(a[:TRAIN_BATCH]) for a in (rgb, depth, mask, label)]
    for _ in range(3):
        step(*t)
    train = median_ms(lambda i: step(*t), max(r // 3, 5))
    out["train_b128"] = {"ms_per_step": round(train, 3), "samples_per_s": round(TRAIN_BATCH / train * 1000, 1)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
