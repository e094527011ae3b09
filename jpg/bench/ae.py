"""Autoencoder training: one jitted step of the ``ae`` stage, in samples per second."""

from __future__ import annotations

import time

import jax
import numpy as np

from jpg import autoencoder as ae
from jpg.bench.common import _fake_batch, _median_ms


def bench_ae(repeats: int = 30, progress: bool = True) -> dict[str, float]:
    """Autoencoder training throughput at batch 128 on 64 x 64 observations (one jitted step:
    preprocessing, alignment, augmentation, encoder, decoder and success head, the losses,
    the gradient and AdamW; the default ``AEConfig``)."""
    cfg = ae.AEConfig(batch_size=128)
    model = ae.make_model(cfg, (64, 64))
    tx = ae.make_optimizer(cfg, 1000)
    state = ae.init_state(cfg, model, tx)
    step = ae.make_train_step(cfg, model, tx, eye_height_m=0.6)
    rgb, depth, mask, label = _fake_batch(128)
    for _ in range(3):  # compile and warm up
        state, m = step(state, rgb, depth, mask, label)
    jax.block_until_ready(m["loss"])
    times = []
    for _ in range(max(repeats // 3, 5)):
        t0 = time.perf_counter()
        state, m = step(state, rgb, depth, mask, label)
        jax.block_until_ready(m["loss"])
        times.append(time.perf_counter() - t0)
    return {"train_step_ms": _median_ms(times), "train_samples_per_s": 128 / float(np.median(times))}
