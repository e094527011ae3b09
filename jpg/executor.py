"""Where the parallel work runs: a local process pool or a Ray cluster (the ``[run]`` section).

The stages that scale out (collection shards, evaluation episodes, independent SAC runs)
hand their work to an :class:`Executor` as ``map(fn, items, init, init_args)``: ``fn``
and ``init`` are module-level functions; ``init(*init_args)`` runs once in each worker
process before its first item (it builds the env, loads the predictor, ...), and
``fn(item)`` returns what the driver then writes. Nothing is written by a worker: what a
task makes comes back to the driver (through Ray when the machines share no
filesystem), so shards, manifests and logs are written in one place, atomically, as on
one machine.

* ``local`` (default): ``workers`` spawned processes on this machine (0: one per CPU).
* ``ray``: Ray tasks. With no ``address`` Ray starts here with ``workers`` CPUs (0: all);
  ``address = "auto"`` or ``"host:port"`` joins a running cluster (``ray start --head``
  on one machine, ``ray start --address=HOST:PORT`` on the others). A task whose worker
  dies is run again (``max_retries``), so a killed worker loses no finished result.
  Ray is an optional dependency: ``pip install -e ".[ray]"``.

Both give the same results for the same items: every item's work is deterministic and
its outcome does not depend on which worker ran it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from jpg.config import ConfigError, bounds, choices

RAY_TASK_RETRIES = 3
CONNECT_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class RunConfig:
    """The ``[run]`` section of a recipe: where the parallel stages run (no result depends on it)."""

    executor: str = field(default="local", metadata=choices("local", "ray"))
    address: str | None = None  # ray only: None starts Ray here; "auto" or "host:port" joins a cluster
    workers: int = field(default=0, metadata=bounds(0, 4096))  # 0: one per CPU (local), all CPUs (ray)

    def _check(self) -> str | None:
        if self.address is not None and self.executor != "ray":
            return "'address' is for executor = 'ray'"
        if self.address not in (None, "auto") and not _host_port(self.address):
            return f"'address' must be 'auto' or 'host:port', got {self.address!r}"
        return None


def _host_port(address: str) -> tuple[str, int] | None:
    host, _, port = address.rpartition(":")
    return (host, int(port)) if host and port.isdigit() and 0 < int(port) < 65536 else None


# ------------------------------------------------------------------ worker side
_READY: set = set()  # the (init, init_args) this worker process has run


def _run_item(token, init, init_args, fn, item):
    if init is not None and token not in _READY:  # once per map call in each worker process
        init(*init_args)
        _READY.add(token)
    return fn(item)


_POOL_FN = None


def _pool_init(init, init_args, fn) -> None:
    global _POOL_FN
    _POOL_FN = fn
    if init is not None:
        init(*init_args)


def _pool_call(item):
    return _POOL_FN(item)


# ------------------------------------------------------------------ the executor
class Executor:
    """Run ``fn`` over items in worker processes, locally or on Ray; a context manager."""

    def __init__(self, cfg: RunConfig | None = None):
        self.cfg = cfg or RunConfig()
        self._ray = None
        self._started_ray = False

    @property
    def kind(self) -> str:
        return self.cfg.executor

    @property
    def shares_filesystem(self) -> bool:
        """Whether the workers see the driver's files (local, or Ray started on this machine)."""
        return self.cfg.executor == "local" or self.cfg.address is None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._ray is not None and self._ray.is_initialized():
            self._ray.shutdown()
        self._ray = None

    def workers(self, n_items: int) -> int:
        """How many worker processes ``map`` uses for ``n_items`` items."""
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
        ctx = mp.get_context("spawn")  # fork after JAX has started can deadlock
        with ctx.Pool(self.workers(len(items)), _pool_init, (init, init_args, fn)) as pool:
            yield from (pool.imap if ordered else pool.imap_unordered)(_pool_call, items)

    def _map_ray(self, fn, items, init, init_args, ordered) -> Iterator:
        ray = self.ray()
        task = ray.remote(max_retries=RAY_TASK_RETRIES)(_run_item)
        args = ray.put(init_args)
        token = uuid.uuid4().hex
        window = 2 * self.workers(len(items))  # tasks in flight: enough to keep every CPU busy
        refs, todo, pending = {}, list(enumerate(items)), []
        done: dict[int, object] = {}
        next_out = 0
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
                    value = ray.get(ref)
                    if not ordered:
                        yield value
                        continue
                    done[i] = value
                    while next_out in done:
                        yield done.pop(next_out)
                        next_out += 1
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)


# ------------------------------------------------------------------ files that travel
def pack(root: str | Path, folders: list[str | Path]) -> dict[str, bytes]:
    """``{path relative to root: bytes}`` of every file under ``folders`` (relative to
    ``root``, or absolute inside it), for workers that do not share the driver's filesystem."""
    root = Path(root)
    out = {}
    for folder in folders:
        folder = Path(folder)
        folder = folder.relative_to(root) if folder.is_absolute() else folder
        base = root / folder
        if base.is_file():
            out[str(Path(folder))] = base.read_bytes()
            continue
        for p in sorted(base.rglob("*")) if base.is_dir() else []:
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
