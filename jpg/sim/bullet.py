"""PyBullet, imported without a word: the one place that imports it.

PyBullet's C code prints "pybullet build time: ..." (on stderr) when imported and
"argv[0]=" (on stdout) when a client connects, once per process: once per worker of every
stage, between a run's progress lines. :func:`quiet_c_output` silences the two file
descriptors for the length of such a call.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys


@contextlib.contextmanager
def quiet_c_output():
    """File descriptors 1 and 2 sent to /dev/null for the length of the block: PyBullet's C
    code prints "pybullet build time: ..." (on stderr) when imported and "argv[0]=" (on
    stdout) when a client connects, once per process, so once per worker into the user's
    log. Python's own streams are flushed first, and C's buffers before the descriptors
    come back; an exception leaves the block after they are back, so it is seen."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()
    saved, null = [], os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in (1, 2):
            with contextlib.suppress(OSError):
                saved.append((fd, os.dup(fd)))
                os.dup2(null, fd)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(null)


with quiet_c_output():
    import pybullet
import pybullet_data  # noqa: E402
from pybullet_utils import bullet_client  # noqa: E402


class Client(bullet_client.BulletClient):
    """A ``BulletClient`` that looks each PyBullet function up once.

    ``BulletClient`` builds a new partial function (with its client id) on every attribute
    access, through ``inspect``: in a step loop that is a few microseconds per call, a few
    per cent of the env's time. Here the first lookup of a name is kept on the instance, so
    later ones are plain attribute reads; the calls and their results are the same.
    ``disconnect`` is looked up afresh each time (``BulletClient`` marks the client gone).
    """

    def __getattr__(self, name):
        attribute = super().__getattr__(name)
        if name != "disconnect" and not name.startswith("__"):
            self.__dict__[name] = attribute
        return attribute


__all__ = ["Client", "bullet_client", "pybullet", "pybullet_data", "quiet_c_output"]
