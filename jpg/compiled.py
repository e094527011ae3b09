"""Jitted programs kept for the next caller with the same owner.

``jax.jit(obj.method)`` makes a new jitted function on every call, whose cache starts empty:
a fresh SAC agent's or network's jitted ``init`` compiled again each time (2-4 s for SAC's,
where op by op the second call is cached by JAX already). :func:`jit_method` keeps one jitted
function per equal owner, so equal agents, modules and configs share one compilation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Hashable

import jax


def jit_method(owner: Hashable, name: str) -> Callable:
    """``jax.jit(getattr(owner, name))``, one per equal ``owner`` (a frozen dataclass, a flax
    module: hashable, and equal when their fields are), kept for later calls. The method must
    be pure in ``owner``'s fields, as a jitted method is anyway. An owner that cannot be
    hashed (a list in a field where a tuple belongs) gets a fresh one each time."""
    try:
        return _kept(owner, name)
    except TypeError:
        return jax.jit(getattr(owner, name))


@functools.lru_cache(maxsize=64)
def _kept(owner: Hashable, name: str) -> Callable:
    return jax.jit(getattr(owner, name))
