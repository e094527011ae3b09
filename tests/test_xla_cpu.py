"""jpg.xla_cpu: the predictor's programs by batch size, and the chunked large-batch program."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import xla_cpu
from jpg.xla_cpu import Programs, in_chunks


def test_in_chunks_is_the_function_row_by_row():
    seen = []

    def fn(x, y):
        seen.append(x.shape[0])  # the batch each trace sees
        return x * 2.0 + y.sum(-1)[:, None]

    x = np.arange(70 * 3, dtype=np.float32).reshape(70, 3)
    y = np.ones((70, 4), np.float32)
    out = jax.jit(in_chunks(fn, 32))(x, y)
    np.testing.assert_array_equal(out, x * 2.0 + 4.0)
    assert out.shape == (70, 3) and seen == [32]  # three chunks of 32, the last one padded
    seen.clear()
    np.testing.assert_array_equal(jax.jit(in_chunks(fn, 32))(x[:32], y[:32]), x[:32] * 2.0 + 4.0)
    assert seen == [32]  # at most one chunk: fn as it is
    with pytest.raises(TypeError):
        in_chunks(fn, 32)(jnp.ones((40, 3)))  # fn's own error for a missing argument


def test_programs_give_the_same_values_whatever_the_batch_or_client():
    w = jnp.arange(12, dtype=jnp.float32).reshape(4, 3) / 10.0

    def latent(rgb, depth, mask):
        return rgb @ w + depth.sum(-1, keepdims=True) * mask.sum(-1, keepdims=True)

    def prob(z):
        return jax.nn.sigmoid(z.sum(-1))

    def predict(rgb, depth, mask):
        return prob(latent(rgb, depth, mask))

    rng = np.random.default_rng(0)
    x = [rng.normal(size=(50, 4)).astype(np.float32) for _ in range(3)]
    for own in (False, True):
        progs = Programs(predict, latent, prob, own_client=own)
        assert progs.compiled_small is None and progs.device is None  # nothing compiled for small batches yet
        small_p, small_z, small_prob = progs.small()
        assert progs.compiled_small is not None
        if not own:
            assert progs.device is None and small_z is progs.encode  # JAX's client: the batch programs
        elif hasattr(os, "sched_setaffinity") and xla_cpu.own_cpu_device() is not None:
            assert progs.device is xla_cpu.own_cpu_device()
        few = [a[: xla_cpu.SMALL_BATCH] for a in x]
        want = np.asarray(jax.jit(predict)(*few))
        np.testing.assert_allclose(np.asarray(small_p(*few)), want, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(progs.predict(*x)), np.asarray(jax.jit(predict)(*x)), rtol=1e-6)
        z = small_z(*few)
        np.testing.assert_allclose(np.asarray(small_prob(z)), want, rtol=1e-6)
