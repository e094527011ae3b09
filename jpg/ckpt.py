"""Checkpoints: orbax's layout and commit protocol, with a restricted pickle payload.

Layout::

    DIR/<step>/state.pkl       the tree as plain data: nested dicts/lists of numpy arrays
    DIR/<step>/metadata.json   {"step", "sha256" of state.pkl, "format", "time", "user": ...}

A save writes into a temporary sibling ``DIR/.tmp-<step>-<pid>``, fsyncs both files
and the folder, then renames it into place: a crash at any point leaves either the
old checkpoint or the new one, never half of one. Leftovers of a crashed save are
removed by the next save; only the newest ``keep`` steps are kept.

Loading checks the sha256 recorded in the metadata and unpickles with an unpickler
that allows numpy's array reconstruction and nothing else, so a tampered or hostile
file is refused with :class:`CheckpointError` and runs no code. Restoring into a
``template`` checks every leaf's path, shape and dtype and names the first that differs.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "jpg-ckpt-1"
STATE = "state.pkl"
METADATA = "metadata.json"

# The only globals a checkpoint may name: what numpy needs to rebuild arrays and dtypes.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
}


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, damaged, hostile, or of another structure."""


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise CheckpointError(
            f"refusing to load {module}.{name}: a checkpoint may hold only numpy arrays and plain containers"
        )


# ------------------------------------------------------------------ plain data
def to_plain(tree: Any) -> Any:
    """The tree as plain data: flax state dicts of numpy arrays (on the host)."""
    import jax
    from flax import serialization

    state = serialization.to_state_dict(jax.device_get(tree))
    return _plain(state, "")


def _plain(x: Any, path: str) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v, f"{path}/{k}") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v, f"{path}/{i}") for i, v in enumerate(x)]
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    arr = np.asarray(x)
    if arr.dtype == object:
        raise TypeError(f"checkpoint leaf {path or '/'} is not numeric data: {type(x).__name__}")
    return arr


# -------------------------------------------------------------------- writing
def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def steps(directory: str | Path) -> list[int]:
    """The complete checkpoints' steps in ``directory``, ascending."""
    d = Path(directory)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        if p.is_dir() and p.name.isdigit() and (p / STATE).is_file() and (p / METADATA).is_file():
            out.append(int(p.name))
    return sorted(out)


def latest_step(directory: str | Path) -> int | None:
    """The newest complete checkpoint's step, or None when there is none."""
    s = steps(directory)
    return s[-1] if s else None


def save(directory: str | Path, step: int, tree: Any, metadata: dict | None = None, keep: int = 3) -> Path:
    """Save ``tree`` as checkpoint ``step`` of ``directory``; return its folder.

    ``metadata`` (JSON-serialisable) is stored beside it and returned by :func:`metadata`.
    Only the newest ``keep`` checkpoints are kept.
    """
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    step = int(step)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for stale in d.glob(".tmp-*"):  # a crashed save's leftovers
        shutil.rmtree(stale, ignore_errors=True)
    payload = pickle.dumps(to_plain(tree), protocol=4)
    meta = {
        "format": FORMAT,
        "step": step,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "bytes": len(payload),
        "time": time.time(),
        "user": metadata or {},
    }
    blob = json.dumps(meta, indent=1).encode()  # fails here, before any file, if not JSON
    tmp = d / f".tmp-{step}-{os.getpid()}"
    tmp.mkdir()
    _write(tmp / STATE, payload)
    _write(tmp / METADATA, blob)
    _fsync_dir(tmp)
    final = d / str(step)
    if final.exists():  # overwrite: move the old one aside first, so one always exists
        old = d / f".tmp-old-{step}-{os.getpid()}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_dir(d)
    for s in steps(d)[:-keep]:
        shutil.rmtree(d / str(s), ignore_errors=True)
    return final


# -------------------------------------------------------------------- reading
def metadata(directory: str | Path, step: int | None = None) -> dict:
    """The metadata of checkpoint ``step`` (default: the latest)."""
    folder = _folder(directory, step)
    try:
        return json.loads((folder / METADATA).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {folder}: unreadable {METADATA}: {e}") from None


def _folder(directory: str | Path, step: int | None) -> Path:
    d = Path(directory)
    if step is None:
        step = latest_step(d)
        if step is None:
            raise CheckpointError(f"no checkpoint in {d}")
    folder = d / str(int(step))
    if not (folder / STATE).is_file() or not (folder / METADATA).is_file():
        raise CheckpointError(f"no complete checkpoint at step {step} in {d} (have: {steps(d)})")
    return folder


def restore(directory: str | Path, step: int | None = None, template: Any = None) -> Any:
    """Load checkpoint ``step`` (default: the latest) of ``directory``.

    Without ``template`` returns the plain state dict; with one, a tree of the
    template's type with the stored values, after checking that every leaf's path,
    shape and dtype match.
    """
    folder = _folder(directory, step)
    meta = metadata(directory, int(folder.name))
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {folder}: unknown format {meta.get('format')!r}, expected {FORMAT!r}")
    payload = (folder / STATE).read_bytes()
    if hashlib.sha256(payload).hexdigest() != meta.get("sha256"):
        raise CheckpointError(
            f"checkpoint {folder}: {STATE} does not match the sha256 in {METADATA} (damaged or tampered)"
        )
    try:
        state = _RestrictedUnpickler(io.BytesIO(payload)).load()
    except CheckpointError as e:
        raise CheckpointError(f"checkpoint {folder}: {e}") from None
    except Exception as e:
        raise CheckpointError(f"checkpoint {folder}: {STATE} cannot be unpickled: {e}") from None
    if template is None:
        return state
    from flax import serialization

    expected = to_plain(template)
    _check_same(expected, state, "", folder)
    return serialization.from_state_dict(template, _like(expected, state))


def _check_same(expected: Any, got: Any, path: str, folder: Path) -> None:
    where = path or "/"
    if isinstance(expected, dict):
        if not isinstance(got, dict):
            raise CheckpointError(f"checkpoint {folder}: leaf {where} is {type(got).__name__}, the template has a dict")
        missing = sorted(set(expected) - set(got))
        extra = sorted(set(got) - set(expected))
        if missing or extra:
            raise CheckpointError(
                f"checkpoint {folder}: at {where} the keys differ from the template: "
                f"missing {[f'{path}/{k}' for k in missing]}, unexpected {[f'{path}/{k}' for k in extra]}"
            )
        for k in expected:
            _check_same(expected[k], got[k], f"{path}/{k}", folder)
    elif isinstance(expected, list):
        if not isinstance(got, list) or len(got) != len(expected):
            raise CheckpointError(
                f"checkpoint {folder}: leaf {where} is not a list of {len(expected)} like the template"
            )
        for i, (e, g) in enumerate(zip(expected, got)):
            _check_same(e, g, f"{path}/{i}", folder)
    elif isinstance(expected, np.ndarray):
        g = np.asarray(got) if isinstance(got, (bool, int, float)) else got
        if not isinstance(g, np.ndarray):
            raise CheckpointError(
                f"checkpoint {folder}: leaf {where} is {type(got).__name__}, the template has an array"
            )
        if g.shape != expected.shape:
            raise CheckpointError(
                f"checkpoint {folder}: leaf {where} has shape {g.shape}, the template expects {expected.shape}"
            )
        if g.dtype != expected.dtype:
            raise CheckpointError(
                f"checkpoint {folder}: leaf {where} has dtype {g.dtype}, the template expects {expected.dtype}"
            )
    elif type(expected) is not type(got) and not (expected is None and got is None):
        raise CheckpointError(
            f"checkpoint {folder}: leaf {where} is {type(got).__name__}, the template has {type(expected).__name__}"
        )


def _like(expected: Any, got: Any) -> Any:
    """Lists back to the template's containers where flax expects dicts keyed '0', '1', ..."""
    if isinstance(expected, dict):
        return {k: _like(expected[k], got[k]) for k in expected}
    if isinstance(expected, list):
        return [_like(e, g) for e, g in zip(expected, got)]
    return got
