"""The replay ring buffer: pure add/sample, wrap-around, masked writes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpg import replay


def _item(v):
    return {"x": jnp.full((2,), v, jnp.float32), "r": jnp.asarray(v, jnp.float32)}


def test_add_fills_then_overwrites_oldest():
    buf = replay.init(3, _item(0.0))
    for v in (1.0, 2.0, 3.0, 4.0):
        buf = replay.add(buf, _item(v))
    assert int(buf.size) == 3 and int(buf.ptr) == 1
    np.testing.assert_array_equal(buf.data["r"], [4.0, 2.0, 3.0])
    assert int(replay.last_index(buf)) == 0


def test_invalid_add_changes_nothing_even_when_full():
    buf = replay.init(2, _item(0.0))
    buf = replay.add(buf, _item(1.0))
    buf = replay.add(buf, _item(2.0))
    same = jax.jit(replay.add)(buf, _item(9.0), False)
    for a, b in zip(jax.tree_util.tree_leaves(buf), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(a, b)


def test_sample_draws_only_stored_transitions():
    buf = replay.init(100, _item(0.0))
    for v in (5.0, 6.0, 7.0):
        buf = replay.add(buf, _item(v))
    s = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.key(0), 500)
    assert set(np.asarray(s["r"]).tolist()) == {5.0, 6.0, 7.0}
    assert s["x"].shape == (500, 2)


def test_add_is_pure():
    buf = replay.init(4, _item(0.0))
    replay.add(buf, _item(1.0))
    assert int(buf.size) == 0 and float(buf.data["r"].sum()) == 0.0


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity"):
        replay.init(0, _item(0.0))


def test_filled_keeps_the_stored_rows_and_pad_gives_back_the_same_buffer():
    buf = replay.init(8, _item(0.0))
    for v in (1.0, 2.0, 3.0):
        buf = replay.add(buf, _item(v))
    small = replay.filled(buf)
    assert small.capacity == 3 and int(small.size) == 3 and int(small.ptr) == 3
    np.testing.assert_array_equal(small.data["r"], [1.0, 2.0, 3.0])
    back = replay.pad(small, 8)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(buf)):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype and a.shape == b.shape
    # full (wrapped): every row is kept
    for v in range(10):
        buf = replay.add(buf, _item(float(v)))
    assert replay.filled(buf).capacity == 8
    empty = replay.filled(replay.init(8, _item(0.0)))
    assert empty.capacity == 0 and replay.pad(empty, 8).capacity == 8
    with pytest.raises(ValueError, match="capacity 2"):
        replay.pad(small, 2)
