"""Progress bars: tqdm on a terminal; off one (a log file, a pipe, CI, ``nohup``) one plain
line every ``LOG_INTERVAL_S`` seconds at most per bar, so that logs stay small.
"""

from __future__ import annotations

import sys
import threading

from tqdm import tqdm

LOG_INTERVAL_S = 10.0


class _Lines:
    """A text stream for tqdm off a terminal: each refresh becomes a line of its own."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, s: str) -> None:
        s = s.replace("\r", "\n").replace("\x1b[A", "")
        if s.strip():
            self.stream.write(s.strip("\n") + "\n")

    def flush(self) -> None:
        self.stream.flush()


class Bar(tqdm):
    """A tqdm bar whose postfix waits for the next timed refresh when it writes to a log."""

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs):
        super().set_postfix(ordered_dict, refresh=refresh and not getattr(self, "_to_log", False), **kwargs)


def bar(iterable=None, *, progress: bool = True, file=None, **kwargs) -> Bar:
    """``tqdm(iterable, **kwargs)``, hidden when ``progress`` is false; off a terminal it
    writes a line every ``LOG_INTERVAL_S`` seconds at most (and when it closes)."""
    stream = sys.stderr if file is None else file
    isatty = getattr(stream, "isatty", None)
    to_log = not (isatty is not None and isatty())
    if to_log:
        kwargs.update(
            file=_Lines(stream), mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, ncols=100, ascii=True
        )
        kwargs.pop("position", None)
    else:
        kwargs["file"] = stream
    b = Bar(iterable, disable=not progress, **kwargs)
    b._to_log = to_log
    return b


def in_worker() -> None:
    """Bars of a worker process write under a thread lock, not tqdm's default, which also makes
    a multiprocessing lock (a named semaphore). A spawned worker shares that lock with no other
    process anyway, and a worker terminated mid-item (a map stopped early) would leave it to
    Python's resource tracker, which warns of "leaked semaphore objects" when the driver exits."""
    tqdm.set_lock(threading.RLock())
