"""The seam between the predictor and XLA:CPU: how its three functions are compiled.

:class:`Programs` takes the predictor's pure functions (P of observations, their latent, P
of a latent) and compiles each where it runs fastest; the predictor asks it for a program
by batch size and knows nothing else of XLA. Each variant is there because a row of
``python -m jpg.bench gsp`` (docs/benchmarks.md) measured it faster, with the same bits:

* **batches above** :data:`SMALL_BATCH`: ``jax.jit`` of the function run over chunks of
  :data:`BATCH_CHUNK` observations (:func:`in_chunks`): the benchmark's batch-256 row;
* **batches up to** :data:`SMALL_BATCH`: P compiled with :data:`SMALL_BATCH_OPTIONS`:
  its one-observation row;
* and those on this process's private synchronous one-thread CPU client
  (:func:`own_cpu_device`), where it can be made: the one-observation row again, against
  JAX's client (``_jax_client``) and JAX without async dispatch (``_sync``).

Where the private client cannot be made, every program runs on JAX's client, as it would
without this module.
"""

from __future__ import annotations

import os
import threading
import warnings

import jax
import jax.numpy as jnp
from jax.sharding import SingleDeviceSharding

SMALL_BATCH = 8  # batches up to this size use SMALL_BATCH_OPTIONS
# XLA:CPU options for the small-batch predictor: Eigen's kernels in place of YNNPACK's fusions,
# faster at batch 1 (measured interleaved in one process: ``python -m jpg.bench gsp``). Despite the name of
# the second flag, XLA still hands parts of the work (the alignment's fusion, Eigen's
# contractions) to its thread pool; no option found turns that off per executable.
SMALL_BATCH_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_multi_thread_eigen": False}

# Batches above BATCH_CHUNK run as a loop over chunks of that many observations
# (:func:`in_chunks`): a chunk's activations stay in the cache between the encoder's layers,
# where a whole batch of 256 streams tens of MB through memory at every layer (1.4-1.6x the
# throughput at batch 256, ``python -m jpg.bench gsp``; the same bits)
BATCH_CHUNK = 32


_OWN = {"pid": None, "client": None}  # own_cpu_device()'s client, one per process
_OWN_LOCK = threading.Lock()


def own_cpu_device():
    """The device of this process's private XLA CPU client for small batches, or None.

    JAX's own CPU client hands each computation to a worker thread (async dispatch) and
    splits its kernels over a pool of one thread per CPU: for one observation the hand-offs
    and wake-ups cost more than the work (``python -m jpg.bench gsp``, docs/benchmarks.md). This client dispatches
    synchronously, so the work runs on the calling thread, and its intra-op pool has one
    thread (XLA sizes it by the CPUs the creating thread may use, and the thread is pinned
    to one of them only while the client is made), so no other thread is woken. JAX's
    client, its settings and every other computation are left as they are.

    None where it cannot be made (no ``os.sched_setaffinity``, i.e. not Linux; affinity
    refused; a jaxlib without a working ``xla_client.make_cpu_client``; each but the first
    with a warning): then small batches run on JAX's client, as before. Made on first use,
    once per process (a forked child makes its own).
    """
    with _OWN_LOCK:
        if _OWN["pid"] != os.getpid():
            _OWN.update(pid=os.getpid(), client=_make_own_client())
        client = _OWN["client"]
    return None if client is None else client.devices()[0]


def _make_own_client():
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        from jaxlib import xla_client

        make = xla_client.make_cpu_client
    except (ImportError, AttributeError):
        warnings.warn("this jaxlib has no xla_client.make_cpu_client: small batches use JAX's CPU client", stacklevel=3)
        return None
    jax.devices("cpu")  # JAX's own backend first, so that its start-up (and logging set-up) comes before
    allowed = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(allowed)})  # this thread only, and only while the client is made
        try:
            return make(asynchronous=False)
        finally:
            os.sched_setaffinity(0, allowed)
    except (OSError, RuntimeError, TypeError) as e:  # a sandbox that refuses affinity, another jaxlib
        warnings.warn(f"no CPU client of its own for small batches ({e}); they use JAX's", stacklevel=3)
        return None


def in_chunks(fn, chunk: int = BATCH_CHUNK):
    """``fn`` (arrays with a leading batch axis -> one array with it) run on chunks of ``chunk``
    rows in a ``lax.map``, the last chunk padded with zeros and the padding cut off; batches
    of at most ``chunk`` go to ``fn`` as they are. For row-wise ``fn`` the result is ``fn``'s."""

    def run(*xs):
        b = xs[0].shape[0]
        if b <= chunk:
            return fn(*xs)
        n = -(-b // chunk)
        xs = tuple(jnp.pad(x, [(0, n * chunk - b)] + [(0, 0)] * (x.ndim - 1)) for x in xs)
        out = jax.lax.map(lambda a: fn(*a), tuple(x.reshape(n, chunk, *x.shape[1:]) for x in xs))
        return out.reshape(n * chunk, *out.shape[2:])[:b]

    return run


class Programs:
    """The compiled forms of ``predict(rgb, depth, mask) -> (B,)``, ``latent(rgb, depth,
    mask) -> (B, D)`` and ``prob(z) -> (B,)`` (each with the parameters as constants).

    ``predict``, ``encode``, ``prob``: for batches of any size (above :data:`SMALL_BATCH`, in
    chunks); :meth:`small`: ``(predict, encode, prob)`` for batches of up to
    :data:`SMALL_BATCH`, compiled on first use, on :func:`own_cpu_device` when ``own_client``
    and it can be made (``device``: that device, else None). ``compiled_small``: :meth:`small`'s
    programs once made (None before), for a caller's fast path.
    """

    def __init__(self, predict, latent, prob, own_client: bool = True):
        self.prob = jax.jit(prob)
        self.encode = jax.jit(in_chunks(latent))
        self.predict = jax.jit(in_chunks(predict))
        self.own_client = bool(own_client)
        self._fns = (predict, latent, prob)
        self.compiled_small = None
        self.device = None

    def small(self):
        """``(predict, encode, prob)`` for batches of up to :data:`SMALL_BATCH`."""
        if self.compiled_small is None:
            device = own_cpu_device() if self.own_client else None
            self.device = device
            predict, latent, prob = self._fns
            if device is None:  # JAX's client: the latent and P are the programs batches use
                self.compiled_small = (jax.jit(predict, compiler_options=SMALL_BATCH_OPTIONS), self.encode, self.prob)
            else:  # numpy inputs go straight to that client; results come back from it
                on = {"in_shardings": SingleDeviceSharding(device), "out_shardings": SingleDeviceSharding(device)}
                small = jax.jit(predict, compiler_options=SMALL_BATCH_OPTIONS, **on)
                self.compiled_small = (small, jax.jit(latent, **on), jax.jit(prob, **on))
        return self.compiled_small
