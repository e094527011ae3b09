"""jpg.compiled: one jitted function per equal owner."""

from __future__ import annotations

import jax
import numpy as np

from jpg.compiled import jit_method
from jpg.sac import SAC, SACConfig


def test_equal_agents_share_one_compiled_init_and_other_ones_get_their_own():
    a, b = SAC(SACConfig(hidden=(8,)), 5, 2), SAC(SACConfig(hidden=(8,)), 5, 2)
    other = SAC(SACConfig(hidden=(8, 8)), 5, 2)
    assert a is not b and jit_method(a, "init_eager") is jit_method(b, "init_eager")
    assert jit_method(other, "init_eager") is not jit_method(a, "init_eager")
    program = jit_method(a, "init_eager")
    before = program._cache_size()
    sa = a.init(jax.random.PRNGKey(3))
    sb = b.init(jax.random.PRNGKey(3))  # the second agent's init runs the first's executable
    assert program._cache_size() == before + 1
    for x, y, z in zip(*(jax.tree_util.tree_leaves(s) for s in (sa, sb, a.init_eager(jax.random.PRNGKey(3))))):
        assert np.array_equal(x, y) and np.array_equal(x, z)


def test_a_method_is_looked_up_on_its_owner():
    class Owner:
        def __init__(self, k):
            self.k = k

        def __hash__(self):
            return hash(self.k)

        def __eq__(self, other):
            return self.k == other.k

        def times(self, x):
            return x * self.k[0]

    assert float(jit_method(Owner((3.0,)), "times")(2.0)) == 6.0
    assert float(jit_method(Owner((4.0,)), "times")(2.0)) == 8.0
    unhashable = Owner([1.0])
    assert float(jit_method(unhashable, "times")(2.0)) == 2.0  # fresh each time, not refused
    assert jit_method(unhashable, "times") is not jit_method(unhashable, "times")
