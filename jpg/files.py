"""Files that survive crashes and neighbours: atomic, durable writes, temporary names that say
whose they are, and one process per workdir.

* :func:`write_bytes`, :func:`write_json`: a temporary sibling named after this process,
  fsynced, then renamed over the target (and the folder fsynced): a reader sees the old file
  or the new one, whole, and a crash leaves at most a temporary file.
* :func:`tmp_name` / :func:`remove_stale`: a temporary name holds the pid that made it
  (``.NAME.tmp-<random>-<pid>``); leftovers are removed only when they are this process's or
  their process has died, never another live process's work in progress.
* :class:`WorkdirLock`: an exclusive ``fcntl.flock`` on ``<workdir>/.lock`` for a command's
  whole run; a second process on a busy workdir is refused at once, naming the holder's pid.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import math
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any

_TMP = re.compile(r"\.tmp-(?:.+-)?([0-9]+)$")  # a temporary name ends in its process's pid


def fsync_dir(path: str | Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tmp_name(path: str | Path) -> Path:
    """A temporary sibling of ``path`` that names this process: ``.NAME.tmp-<random>-<pid>``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{tmp_tag()}")


def tmp_tag() -> str:
    """``<random>-<pid>``: what ends every temporary name (the pid last, for :func:`owner`)."""
    return f"{uuid.uuid4().hex[:8]}-{os.getpid()}"


def owner(path: str | Path) -> int | None:
    """The pid that ends a temporary name (:func:`tmp_name`, ``ckpt``'s ``.tmp-<step>-<tag>``),
    else None."""
    m = _TMP.search(Path(path).name)
    return int(m.group(1)) if m else None


def pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def remove_stale(folder: str | Path, pattern: str = ".*.tmp-*") -> list[Path]:
    """Remove the temporary files and folders matching ``pattern`` in ``folder`` that a dead
    process left (or this one: a save of ours that failed); return them. Another live
    process's are left alone, and so is a name that holds no pid."""
    gone = []
    for p in Path(folder).glob(pattern):
        pid = owner(p)
        if pid is None or (pid != os.getpid() and pid_alive(pid)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        gone.append(p)
    return gone


def write_synced(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (in place) and fsync it: the file of a folder that is renamed
    into place afterwards (a checkpoint's), or the temporary file of :func:`write_bytes`."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        write_synced(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def write_json(path: str | Path, obj: Any, indent: int | None = 1) -> Path:
    """``obj`` as standard JSON, through :func:`write_bytes` (serialised first: a value JSON
    cannot hold fails before any file is touched). Standard JSON has no NaN or infinity: such
    a float is written as ``null`` (:func:`finite`), so that any JSON reader (``jq``, a
    browser) takes every file the project writes."""
    text = json.dumps(finite(obj), indent=indent, allow_nan=False)
    return write_bytes(path, text.encode())


def finite(obj: Any) -> Any:
    """``obj`` with every float that is NaN or infinite replaced by ``None`` (in dicts, lists
    and tuples, which become lists); the rest as it is."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def write_lines(path: str | Path, lines: list[str]) -> Path:
    """A JSONL file's ``lines`` (without their newlines), through :func:`write_bytes`."""
    return write_bytes(path, "".join(line + "\n" for line in lines).encode())


_RENAMEAT2 = None


def exchange(a: str | Path, b: str | Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    platform or the filesystem has no such call."""
    global _RENAMEAT2
    if _RENAMEAT2 is None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            _RENAMEAT2 = libc.renameat2
        except (OSError, AttributeError):
            _RENAMEAT2 = False
    if _RENAMEAT2 is False:
        return False
    at_fdcwd, rename_exchange = -100, 2
    if _RENAMEAT2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


class BusyError(RuntimeError):
    """Another live process holds the workdir's lock."""


class WorkdirLock:
    """An exclusive lock on a workdir for one command (a context manager; see the module
    docstring). The lock file keeps the holder's pid, for the message another process gets."""

    def __init__(self, workdir: str | Path, what: str = "a jpg command"):
        self.path = Path(workdir) / ".lock"
        self.what = what
        self._fd: int | None = None

    def __enter__(self) -> WorkdirLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise BusyError(
                    f"{self.path.parent} is in use by another process ({holder}); one run per workdir: "
                    "wait for it to end, or use another --workdir"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, {self.what}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
