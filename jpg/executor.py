"""Where the parallel work runs: a local process pool or a Ray cluster (the ``[run]`` section).

The stages that scale out (collection shards, evaluation episodes, independent SAC runs)
hand their work to an :class:`Executor` as ``map(fn, items, init, init_args)``: ``fn``
and ``init`` are module-level functions; ``init(*init_args)`` runs once in each worker
process before its first item (it builds the env, loads the predictor, ...), and
``fn(item)`` returns what the driver then writes. Nothing is written by a worker: what a
task makes comes back to the driver (through Ray when the machines share no
filesystem), so shards, manifests and logs are written in one place, atomically, as on
one machine.

* ``local`` (default): ``workers`` spawned processes on this machine (0: one per CPU). A map
  whose every item finished leaves its workers idle for the next one: a map with the same
  ``fn``, ``init`` and equal ``init_args`` (the evaluation's tables, on the same models)
  runs on them, its ``init`` not run again; any other map, or :meth:`Executor.close`, stops
  them first.
* ``inline``: one worker, this process: ``init`` and every item run here, in order, with no
  process to spawn and JAX's compilations kept between maps (tests, notebooks, debugging
  a worker with pdb). A worker that crashes takes the driver with it.
* ``ray``: Ray tasks. With no ``address`` Ray starts here with ``workers`` CPUs (0: all);
  ``address = "auto"`` or ``"host:port"`` joins a running cluster (``ray start --head``
  on one machine, ``ray start --address=HOST:PORT`` on the others). A task whose worker
  dies is run again (``max_retries``), so a killed worker loses no finished result.
  Ray is an optional dependency: ``pip install -e ".[ray]"``.

On both, a worker whose ``init`` raises ends the map with a :class:`WorkerError` holding the
worker's exception and traceback (every worker would fail alike: nothing is retried), and so
do workers that die mid-item more often than the retry budget (``LOCAL_RETRIES``,
``RAY_TASK_RETRIES``) allows. A process pool left alone replaces a dead worker for ever.

Both give the same results for the same items: every item's work is deterministic and
its outcome does not depend on which worker ran it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import traceback
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from jpg import progress
from jpg.config import ConfigError
from jpg.configs import RunConfig, _host_port
from jpg.stop import die_with_parent
from jpg.workdir import absolute

RAY_TASK_RETRIES = 3
LOCAL_RETRIES = 3  # a local pool whose worker died is rebuilt this many times in one map
CONNECT_TIMEOUT_S = 3.0


class WorkerError(RuntimeError):
    """A worker process could not start (its ``init`` raised; the message holds the worker's
    exception and traceback), or workers died more often than the retry budget allows."""


def _init_failed(exc: BaseException) -> WorkerError:
    tb = "".join(traceback.format_exception(exc)).rstrip()
    return WorkerError(f"a worker process could not start: {type(exc).__name__}: {exc}\n\nin the worker:\n{tb}")


# ------------------------------------------------------------------ worker side
_READY: set = set()  # the (init, init_args) this worker process has run


def _run_item(token, init, init_args, fn, item):
    if init is not None and token not in _READY:  # once per map call in each worker process
        try:
            init(*init_args)
        except Exception as e:  # an error, not a retry: every worker would fail the same way
            raise _init_failed(e) from None
        _READY.add(token)
    return fn(item)


_POOL_FN = None
_POOL_INIT_ERROR: WorkerError | None = None


def _pool_init(init, init_args, fn, driver: int | None = None) -> None:
    """A local worker's initializer. It never raises: a process pool replaces a worker whose
    initializer died, for ever, so the error is kept and raised by the worker's first item,
    which carries it to the driver. First of all the worker is tied to its ``driver``'s life
    (:func:`jpg.stop.die_with_parent`): killed, even by SIGKILL, the driver leaves no worker."""
    global _POOL_FN, _POOL_INIT_ERROR
    die_with_parent(driver)
    progress.in_worker()
    _POOL_FN = fn
    if init is not None:
        try:
            init(*init_args)
        except Exception as e:
            _POOL_INIT_ERROR = _init_failed(e)


def _pool_call(item):
    if _POOL_INIT_ERROR is not None:
        raise _POOL_INIT_ERROR
    return _POOL_FN(item)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down without waiting for its running items (an error or Ctrl-C ends the
    map: the driver should not wait minutes for a SAC run whose result nobody reads). A
    terminated worker leaves no semaphore behind: its progress bars use a thread lock
    (:func:`jpg.progress.in_worker`, from :func:`_pool_init`)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()


# ------------------------------------------------------------------ the executor
class _Release:
    """Results as they finish, handed on in item order (``ordered``) or at once."""

    def __init__(self, ordered: bool):
        self.ordered, self.held, self.next = ordered, {}, 0

    def add(self, i: int, value) -> list:
        if not self.ordered:
            return [value]
        self.held[i] = value
        out = []
        while self.next in self.held:
            out.append(self.held.pop(self.next))
            self.next += 1
        return out


class Executor:
    """Run ``fn`` over items in worker processes, locally or on Ray; a context manager."""

    def __init__(self, cfg: RunConfig | None = None):
        self.cfg = cfg or RunConfig()
        self._ray = None
        self._started_ray = False
        self._kept: tuple | None = None  # (key, pool, size): the local workers of the last map that ended

    @property
    def kind(self) -> str:
        return self.cfg.executor

    @property
    def shares_filesystem(self) -> bool:
        """Whether the workers see the driver's files (local, or Ray started on this machine)."""
        return self.cfg.executor != "ray" or self.cfg.address is None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._drop_kept()
        if self._ray is not None and self._ray.is_initialized():
            self._ray.shutdown()
        self._ray = None

    def workers(self, n_items: int) -> int:
        """How many worker processes ``map`` uses for ``n_items`` items."""
        if self.cfg.executor == "inline":
            return 1
        if self.cfg.executor == "ray":
            ray = self.ray()
            n = self.cfg.workers or int(ray.cluster_resources().get("CPU", 1))
        else:
            n = self.cfg.workers or os.cpu_count() or 1
        return max(1, min(n, n_items))

    def ray(self):
        """The ``ray`` module, initialised on first use (started here, or joined)."""
        if self._ray is not None:
            return self._ray
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "[run] executor = 'ray' needs Ray: pip install -e '.[ray]' (or pip install ray)"
            ) from None
        address = self.cfg.address
        kwargs = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        if address is None:
            if not ray.is_initialized():
                ray.init(num_cpus=self.cfg.workers or None, **kwargs)
        else:
            hp = _host_port(address)
            if hp is not None:  # fail in seconds, naming it, rather than in Ray's minute of retries
                try:
                    socket.create_connection(hp, timeout=CONNECT_TIMEOUT_S).close()
                except OSError as e:
                    raise ConnectionError(f"[run] address {address}: no Ray cluster answers there ({e})") from None
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError) as e:
                raise ConnectionError(f"[run] address {address}: cannot join a Ray cluster ({e})") from None
        self._ray = ray
        return ray

    def map(
        self,
        fn: Callable,
        items: list,
        init: Callable | None = None,
        init_args: tuple = (),
        ordered: bool = True,
    ) -> Iterator:
        """Yield ``fn(item)`` for every item: in order, or as they finish (``ordered=False``)."""
        if not items:
            return
        if self.cfg.executor == "ray":
            yield from self._map_ray(fn, items, init, init_args, ordered)
            return
        if self.cfg.executor == "inline":
            yield from self._map_inline(fn, items, init, init_args)
            return
        yield from self._map_local(fn, items, init, init_args, ordered)

    def _map_inline(self, fn, items, init, init_args) -> Iterator:
        """Here, in order: ``init`` once per map, as a worker would (its error is a
        :class:`WorkerError`, as from a worker), then each item."""
        if init is not None:
            try:
                init(*init_args)
            except Exception as e:
                raise _init_failed(e) from None
        for item in items:
            yield fn(item)

    def _map_local(self, fn, items, init, init_args, ordered) -> Iterator:
        """A spawn process pool. A worker that dies mid-item (killed, out of memory, a crash in
        C) breaks the pool: a new one runs the unfinished items, at most ``LOCAL_RETRIES``
        times, and then the map raises :class:`WorkerError`. Finished items are kept.

        A map whose every item finished keeps its workers, idle, until the next map: one with
        the same ``fn``, ``init`` and equal ``init_args`` (an evaluation's tables, one after
        the other, on the same models) runs on them, with no process to spawn and nothing
        to load or compile again; any other map, or :meth:`close`, stops them first. A map
        that ends early (an error, Ctrl-C, a caller that stops reading) stops its workers."""
        ctx = mp.get_context("spawn")  # fork after JAX has started can deadlock
        todo = list(range(len(items)))
        release, breaks = _Release(ordered), 0
        key = (fn, init, init_args)
        while todo:
            size, idle = self.workers(len(todo)), False
            kept = self._take_kept(key, size)
            if kept is not None:
                pool, size = kept
            else:
                pool = ProcessPoolExecutor(
                    size, mp_context=ctx, initializer=_pool_init, initargs=(init, init_args, fn, os.getpid())
                )
            try:
                futures = {pool.submit(_pool_call, items[i]): i for i in todo}
                finished: set[int] = set()
                try:
                    for fut in as_completed(futures):
                        i = futures[fut]
                        value = fut.result()  # an item's own error (or a WorkerError) ends the map here
                        finished.add(i)
                        idle = len(finished) == len(futures)  # every item done: the workers are idle
                        yield from release.add(i, value)
                except BrokenProcessPool:
                    breaks += 1
                    for fut, i in futures.items():  # what finished before the pool broke is kept
                        if i not in finished and fut.done() and not fut.cancelled() and fut.exception() is None:
                            finished.add(i)
                            yield from release.add(i, fut.result())
                    if breaks > LOCAL_RETRIES:
                        raise WorkerError(
                            f"a worker process died {breaks} times (the budget is {LOCAL_RETRIES} retries); "
                            f"{len(todo) - len(finished)} of {len(items)} items unfinished"
                        ) from None
                    print(f"[executor] a worker process died; {len(todo) - len(finished)} items run again", flush=True)
                todo = [i for i in todo if i not in finished]
            finally:
                if idle:
                    self._keep(key, pool, size)
                else:
                    _stop_pool(pool)

    def _take_kept(self, key: tuple, size: int) -> tuple[ProcessPoolExecutor, int] | None:
        """``(pool, its size)``: the kept workers, if their map had ``key``, there are at least
        ``size`` of them and none has died; else None, and any kept ones are stopped."""
        kept, self._kept = self._kept, None
        if kept is None:
            return None
        kept_key, pool, n = kept
        try:
            same = kept_key == key and n >= size
        except Exception:  # init_args that cannot be compared (arrays): no reuse
            same = False
        if same and not getattr(pool, "_broken", False):  # a worker that died idle broke the pool
            return pool, n
        _stop_pool(pool)
        return None

    def _keep(self, key: tuple, pool: ProcessPoolExecutor, size: int) -> None:
        self._drop_kept()
        self._kept = (key, pool, size)

    def _drop_kept(self) -> None:
        kept, self._kept = self._kept, None
        if kept is not None:
            _stop_pool(kept[1])

    def _map_ray(self, fn, items, init, init_args, ordered) -> Iterator:
        ray = self.ray()
        task = ray.remote(max_retries=RAY_TASK_RETRIES)(_run_item)
        args = ray.put(init_args)
        token = uuid.uuid4().hex
        window = 2 * self.workers(len(items))  # tasks in flight: enough to keep every CPU busy
        refs, todo, pending = {}, list(enumerate(items)), []
        release = _Release(ordered)
        try:
            while todo or pending:
                while todo and len(pending) < window:
                    i, item = todo.pop(0)
                    ref = task.remote(token, init, args, fn, item)
                    refs[ref] = i
                    pending.append(ref)
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    i = refs.pop(ref)
                    try:
                        value = ray.get(ref)
                    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as e:
                        raise WorkerError(
                            f"a Ray worker died more often than the budget of {RAY_TASK_RETRIES} retries allows: {e}"
                        ) from None
                    yield from release.add(i, value)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)


# ------------------------------------------------------------------ files that travel
def pack(root: str | Path, folders: list[str | Path], missing_ok: bool = False) -> dict[str, bytes]:
    """``{path relative to root: bytes}`` of every file under ``folders``, for workers that do
    not share the driver's filesystem (or run in another folder). A folder is absolute and
    inside ``root``, or relative to ``root`` (not to the current folder). A folder that does not
    exist is a ``FileNotFoundError`` unless ``missing_ok``: a bundle that silently lacks the
    models would only fail later, in every worker."""
    root = absolute(root)
    out = {}
    for folder in folders:
        folder = Path(folder)
        if folder.is_absolute():
            folder = absolute(folder)
            if not folder.is_relative_to(root):
                raise ValueError(f"pack: {folder} is not inside {root}")
            folder = folder.relative_to(root)
        base = root / folder
        if not base.exists():
            if missing_ok:
                continue
            raise FileNotFoundError(f"pack: {base} does not exist (nothing to send to the workers)")
        if base.is_file():
            out[str(Path(folder))] = base.read_bytes()
            continue
        for p in sorted(base.rglob("*")):
            if p.is_file() and not p.name.startswith("."):
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


def unpack(files: dict[str, bytes], root: str | Path) -> Path:
    """Write a :func:`pack` bundle under ``root``; return ``root``."""
    root = Path(root)
    for rel, data in files.items():
        path = root / rel
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise ValueError(f"a packed file may not leave its folder: {rel}")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return root
