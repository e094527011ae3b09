"""A fixed-capacity ring buffer of transitions as a pytree, with pure ``add`` and ``sample``.

    buf = replay.init(capacity, {"obs": jnp.zeros(129), "action": jnp.zeros(3), ...})
    buf = replay.add(buf, transition)               # overwrites the oldest when full
    buf = replay.add(buf, transition, valid=False)  # a no-op (for branch-free loops)
    batch = replay.sample(buf, key, 256)            # uniform over the stored transitions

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
