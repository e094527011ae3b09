"""Programs made once and kept for the next caller with the same settings.

``jax.jit(obj.method)`` makes a new jitted function on every call, whose cache starts empty:
a fresh SAC agent's or network's jitted ``init`` compiled again each time (2-4 s for SAC's,
where op by op the second call is cached by JAX already), and a training's programs were
compiled again for every training with the same settings. :func:`kept` keeps what a maker
returns per equal arguments; :func:`jit_method` is one such maker, so equal agents, modules
and configs share one compilation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Hashable

import jax


def kept(maxsize: int) -> Callable[[Callable], Callable]:
    """``functools.lru_cache(maxsize)`` for makers of compiled functions: a call whose arguments
    cannot be hashed (a config with a list where a tuple belongs) is made afresh, not refused.
    What the maker returns must depend on its arguments alone (equal arguments, equal
    results), so that a kept one computes what a fresh one would, bit for bit."""

    def wrap(make: Callable) -> Callable:
        cached = functools.lru_cache(maxsize=maxsize)(make)

        @functools.wraps(make)
        def call(*args):
            try:
                hash(args)
            except TypeError:
                return make(*args)
            return cached(*args)

        call.cache_clear = cached.cache_clear
        return call

    return wrap


@kept(maxsize=64)
def jit_method(owner: Hashable, name: str) -> Callable:
    """``jax.jit(getattr(owner, name))``, one per equal ``owner`` (a frozen dataclass, a flax
    module: hashable, and equal when their fields are), kept for later calls. The method must
    be pure in ``owner``'s fields, as a jitted method is anyway."""
    return jax.jit(getattr(owner, name))
