"""A fixed-capacity ring buffer of transitions as a pytree, with pure ``add`` and ``sample``.

    buf = replay.init(capacity, {"obs": jnp.zeros(129), "action": jnp.zeros(3), ...})
    buf = replay.add(buf, transition)               # overwrites the oldest when full
    buf = replay.add(buf, transition, valid=False)  # a no-op (for branch-free loops)
    batch = replay.sample(buf, key, 256)            # uniform over the stored transitions
    small = replay.filled(buf)                      # for a checkpoint: the stored rows only
    buf = replay.pad(small, capacity)               # and back (the rows past ``size`` are zeros)

Every function is pure and jit-friendly: the buffer is a :class:`Replay` of arrays
(``data`` with a leading capacity axis, ``ptr`` the next slot, ``size`` the number
stored), so it lives in a ``lax.scan`` carry and in a checkpoint like any other pytree.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Replay(NamedTuple):
    data: Any  # pytree of arrays with leading axis ``capacity``
    ptr: jax.Array  # int32 (): next slot to write
    size: jax.Array  # int32 (): transitions stored, <= capacity

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def init(capacity: int, example: Any) -> Replay:
    """An empty buffer for ``capacity`` transitions shaped and typed like ``example``."""
    if capacity < 1:
        raise ValueError(f"capacity must be at least 1, got {capacity}")
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    return Replay(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buf: Replay, item: Any, valid: jax.Array | bool = True) -> Replay:
    """``buf`` with ``item`` written at the next slot (the oldest once full); unchanged if not ``valid``."""
    valid = jnp.asarray(valid, bool)

    def write(store, x):
        x = jnp.asarray(x, store.dtype)
        new = jnp.where(valid, x, store[buf.ptr])
        return store.at[buf.ptr].set(new)

    data = jax.tree_util.tree_map(write, buf.data, item)
    cap = buf.capacity
    ptr = jnp.where(valid, (buf.ptr + 1) % cap, buf.ptr).astype(jnp.int32)
    size = jnp.where(valid, jnp.minimum(buf.size + 1, cap), buf.size).astype(jnp.int32)
    return Replay(data, ptr, size)


def last_index(buf: Replay) -> jax.Array:
    """The slot of the most recently added transition (meaningless while empty)."""
    return (buf.ptr - 1) % buf.capacity


def sample(buf: Replay, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly, with replacement, from those stored.

    The buffer must hold at least one transition (the caller checks ``buf.size``).
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree_util.tree_map(lambda x: x[idx], buf.data)


def filled(buf: Replay) -> Replay:
    """``buf`` with only its stored rows (``data[:size]``), for a checkpoint: a buffer of
    capacity 100,000 that holds 10,000 transitions is saved at a tenth of its size. While it
    is not full its transitions are rows ``0 .. size - 1`` and the rest are the zeros of
    :func:`init`, so :func:`pad` gives back the same buffer, bit for bit."""
    return first_rows(buf, int(buf.size))


def first_rows(buf: Replay, n: int) -> Replay:
    """``buf`` cut to its first ``n`` rows (a restore template for a :func:`filled` one)."""
    return Replay(jax.tree_util.tree_map(lambda x: x[:n], buf.data), buf.ptr, buf.size)


def pad(buf: Replay, capacity: int) -> Replay:
    """A :func:`filled` buffer (or any of at most ``capacity`` rows) back at ``capacity``
    rows, the new ones zeros."""
    rows = buf.capacity
    if rows > capacity or int(buf.size) != rows:
        raise ValueError(
            f"a filled buffer has size == rows <= capacity; got {int(buf.size)} stored, {rows} rows, "
            f"capacity {capacity}"
        )

    def grow(x):
        x = jnp.asarray(x)
        return jnp.concatenate([x, jnp.zeros((capacity - rows, *x.shape[1:]), x.dtype)])

    return Replay(jax.tree_util.tree_map(grow, buf.data), buf.ptr, buf.size)
