"""How a run stops: SIGTERM taken as Ctrl-C in the driver, and workers that die with it.

``timeout``, batch schedulers, ``docker stop`` and systemd stop a process with SIGTERM,
which Python does not handle: the driver would die at once, mid-write, and its pool
workers, re-parented to init, would block for ever writing results to a pipe nobody reads.

* :func:`terminate_as_interrupt` (the driver's ``main``): while it is active a SIGTERM
  raises :class:`Terminated`, a ``KeyboardInterrupt``, so the stage stops exactly as on
  Ctrl-C: its pools are shut down, what finished is kept (every save is atomic) and a rerun
  resumes.
* :func:`die_with_parent` (each worker process, first thing): the worker ends within about
  a second of its driver's death, whatever killed the driver, SIGKILL included: a
  parent-death signal on Linux (``prctl(PR_SET_PDEATHSIG)``) and, everywhere, a thread
  that watches the parent's pid.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from collections.abc import Iterator

PR_SET_PDEATHSIG = 1
WATCH_S = 0.5  # how often a worker's watcher looks at its parent


class Terminated(KeyboardInterrupt):
    """The process was sent SIGTERM (handled as Ctrl-C is)."""


def _raise_terminated(signum, frame):
    raise Terminated(f"stopped by signal {signal.Signals(signum).name}")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """While active (in the main thread), SIGTERM raises :class:`Terminated`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def stopped_line(exc: KeyboardInterrupt, where: str) -> tuple[str, int]:
    """The one line a stopped run prints, and its exit code (128 + the signal, as a shell gives)."""
    how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
    code = 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
    return (f"stopped ({how}): what finished is saved in {where}; the same command resumes from it", int(code))


def _watch(parent: int) -> None:
    while True:
        if os.getppid() != parent:  # re-parented: the driver is gone
            os._exit(1)
        threading.Event().wait(WATCH_S)


def die_with_parent(parent: int | None = None) -> None:
    """Make this process end when ``parent`` (default: its parent now) dies."""
    parent = os.getppid() if parent is None else parent
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # it died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent,), name="jpg-watch-parent", daemon=True).start()
