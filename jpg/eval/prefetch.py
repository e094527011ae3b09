"""The evaluation's episodes that need no trained policy, run while the sac stage trains.

The sac stage's runs take different times (ours stops early on scenes its GSP already
rates above tau, the SAC without the GSP always pushes five times), so once the last runs
are under way the other workers would wait. :func:`beside` gives them the eval stage's
validation sweeps of the gated methods without a policy (``heuristic_gsp``,
``random_gsp``): the sweep needs only the autoencoder and the GSP, which the stages before
made. Each finished group of episodes goes into the eval cache as the eval stage would
write it (:class:`jpg.eval.episodes.Plan`), and when the last SAC run ends the rest is
left to the eval stage, which reuses what was made (the cache matches models and
settings). The evaluation's results are the same; the eval stage has less left to do.

Only validation scenes are run here, never a test scene: the test ledger records a look at
the test scenes when the eval stage makes its table, and nothing before that reads them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from jpg.eval import episodes
from jpg.eval import methods as methods_lib
from jpg.executor import Executor
from jpg.recipe import Recipe

_WORKER_ARGS: tuple | None = None


def jobs(recipe: Recipe) -> list[episodes.Job]:
    """The validation sweep's jobs of every gated method of ``eval.methods`` without a
    trained policy: those whose episodes the sac stage's models already allow."""
    free = [m for m in recipe.eval.methods if methods_lib.get(m).gated and methods_lib.get(m).policy is None]
    return episodes.sweep_jobs(recipe, free)


def _init(*args) -> None:
    """A worker's initializer: keeps the eval worker's arguments, loading nothing (a worker
    that only trains never needs the evaluation's models)."""
    global _WORKER_ARGS
    _WORKER_ARGS = args


def _episodes(group: tuple[episodes.Job, ...]) -> list[dict]:
    if episodes._WORKER is None:
        episodes._init_worker(*_WORKER_ARGS)
    return episodes._group_job(group)


def _call(item: tuple[int, Callable, object]) -> tuple[int, object]:
    i, fn, arg = item
    return i, fn(arg)


def beside(ex: Executor, fn: Callable, items: list, workdir: Path, recipe: Recipe) -> tuple[list, int]:
    """``[fn(item) for item in items]`` on ``ex``'s workers, and on each worker with no item
    left to take, the :func:`jobs` not yet cached, until the last item is done; returns the
    items' results in order and how many episode records were made. A local executor only
    (a Ray cluster's idle CPUs are another job's)."""
    free = jobs(recipe) if ex.kind == "local" else []
    todo = episodes.plan(workdir, recipe, free) if free else None
    groups = todo.groups() if todo is not None else []
    if not groups:
        return list(ex.map(fn, items)), 0
    work = [(i, fn, it) for i, it in enumerate(items)]
    work += [(len(items) + k, _episodes, g) for k, g in enumerate(groups)]
    args = episodes.worker_args(workdir, recipe, policies=False)
    out, made = {}, 0
    results = ex.map(_call, work, _init, args, ordered=False)
    try:
        with open(todo.cache, "a") as f:
            for i, value in results:
                if i < len(items):
                    out[i] = value
                    if len(out) == len(items):
                        break
                else:
                    todo.write(f, groups[i - len(items)], value)
                    made += len(value)
    finally:
        results.close()  # the workers still on episodes are stopped; what they finished is cached
    return [out[i] for i in range(len(items))], made
