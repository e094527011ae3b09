"""Checkpoints: orbax's layout and commit protocol, with a payload that is data only.

Layout::

    DIR/<step>/state.pkl       the tree as plain data (see "Payload" below)
    DIR/<step>/metadata.json   {"step", "sha256" of state.pkl, "format", "time", "user": ...}

A save writes into a temporary sibling ``DIR/.tmp-<step>-<pid>``, fsyncs both files
and the folder, then renames it into place: a crash at any point leaves either the
old checkpoint or the new one, never half of one. Leftovers of a crashed save are
removed by the next save; only the newest ``keep`` steps are kept.

Payload (format ``jpg-ckpt-2``): a pickle (protocol 4) of nothing but dicts with str
keys, lists, str, int, float, bool and None, where each numpy array is the 4-tuple
``("jpg.ndarray", dtype, shape, data)``: ``dtype`` one of the names in ``_DTYPES``
(bool and fixed-size integer, float and complex numbers; never object, void,
structured, string or datetime), ``shape`` a list of non-negative ints and ``data``
the C-order bytes, always little-endian. The tree itself never holds a tuple
(:func:`to_plain` turns tuples into lists), so a tuple is always an array and never
user data. numpy scalars are stored as 0-d arrays.

Loading checks the sha256 recorded in the metadata: it proves that ``state.pkl`` is
whole, as written by whoever wrote ``metadata.json``. It does not prove who that was:
anyone who can write the folder can rewrite both files. So the payload is then read
as hostile: its opcodes must be data opcodes with lengths that fit in the file, the
unpickler refuses every global (numpy's included), extension code and persistent id,
and each array is rebuilt with ``np.frombuffer`` from an allowed dtype after checking
that its bytes match its shape. Anything else is a :class:`CheckpointError`, so a
hostile file can at worst give wrong numbers: it can neither run code nor forge
object pointers. Checkpoints of the old format ``jpg-ckpt-1`` (pickled numpy arrays,
whose dtype state could forge pointers) are refused. Restoring into a ``template``
checks every leaf's path, shape and dtype and names the first that differs.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pickle
import pickletools
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "jpg-ckpt-2"
OLD_FORMATS = ("jpg-ckpt-1",)
STATE = "state.pkl"
METADATA = "metadata.json"

_ARRAY = "jpg.ndarray"  # the first item of the tuple that encodes one array
# The dtypes an array may have: the name stored in the file -> the little-endian dtype it decodes to.
_DTYPES = {
    "bool": "|b1",
    "int8": "|i1",
    "int16": "<i2",
    "int32": "<i4",
    "int64": "<i8",
    "uint8": "|u1",
    "uint16": "<u2",
    "uint32": "<u4",
    "uint64": "<u8",
    "float16": "<f2",
    "float32": "<f4",
    "float64": "<f8",
    "complex64": "<c8",
    "complex128": "<c16",
}
_MAX_DEPTH = 100  # containers nested deeper than this are refused (flax/optax trees nest ~10 deep)
_MAX_NDIM = 64  # numpy's own limit
# The opcodes that protocol 4 writes for the payload's types, and no others: no globals,
# calls, object builds, extension codes, persistent ids, sets, or memo PUTs at chosen
# indices (save memoizes with MEMOIZE only; a LONG_BINPUT index would size the memo).
_DATA_OPCODES = frozenset(
    {
        "PROTO", "FRAME", "STOP", "MARK", "MEMOIZE", "BINGET", "LONG_BINGET",
        "EMPTY_DICT", "SETITEM", "SETITEMS", "EMPTY_LIST", "APPEND", "APPENDS",
        "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3",
        "NONE", "NEWTRUE", "NEWFALSE", "BININT", "BININT1", "BININT2", "LONG1", "LONG4", "BINFLOAT",
        "SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8",
    }
)  # fmt: skip


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, damaged, hostile, or of another structure."""


def _show(x: Any, limit: int = 120) -> str:
    """``x`` for an error message: printable and short, whatever a hostile file put in it."""
    s = x if isinstance(x, str) and x.isprintable() else ascii(x)
    return s if len(s) <= limit else s[:limit] + "..."


def _where(path: tuple) -> str:
    return _show("/" + "/".join(str(p) for p in path), 200)


class _DataOnlyUnpickler(pickle.Unpickler):
    """An unpickler that builds plain data only: every global and persistent id is refused.

    Extension codes (EXT1/2/4) are refused too: the registered ones resolve through
    :meth:`find_class`, unregistered ones are an error already."""

    def find_class(self, module: str, name: str):
        raise CheckpointError(
            f"refusing to load {_show(module)}.{_show(name)}: a checkpoint holds only data, "
            "it may name no class or function (numpy's included)"
        )

    def persistent_load(self, pid):
        raise CheckpointError(f"refusing to load persistent id {_show(pid)}: a checkpoint holds only data")


def _scan(payload: bytes) -> None:
    """Refuse a payload with any opcode but data, a length past its end, or bytes after STOP.

    Runs before the unpickler, which would otherwise allocate what a length declares
    before finding the file too short."""
    stop = None
    try:
        for op, arg, pos in pickletools.genops(payload):
            if op.name not in _DATA_OPCODES:
                what = f"{arg.replace(' ', '.')} ({op.name})" if op.name == "GLOBAL" else op.name
                raise CheckpointError(
                    f"refusing to load {_show(what)} at byte {pos} of {STATE}: "
                    "a checkpoint holds only plain containers, numbers, strings and bytes"
                )
            if op.name == "FRAME" and arg > len(payload) - pos - 9:
                raise CheckpointError(f"{STATE} declares a frame of {arg} bytes at byte {pos}, past its end")
            if op.name == "STOP":
                stop = pos
    except CheckpointError:
        raise
    except Exception as e:  # genops: unknown opcode, a length past the end, bad text, ...
        raise CheckpointError(f"{STATE} is not a well-formed pickle: {_show(str(e), 300)}") from None
    if stop is None or stop + 1 != len(payload):
        raise CheckpointError(f"{STATE} has {len(payload) - (stop or 0) - 1} bytes after its end")


def _load(payload: bytes) -> Any:
    """The plain state dict in ``payload`` (numpy arrays as leaves), or CheckpointError."""
    _scan(payload)
    try:
        data = _DataOnlyUnpickler(io.BytesIO(payload)).load()
    except CheckpointError:
        raise
    except RecursionError:
        raise CheckpointError(f"{STATE} nests too deeply") from None
    except Exception as e:
        raise CheckpointError(f"{STATE} cannot be unpickled: {_show(str(e), 300)}") from None
    try:
        return _decode(data, (), set())
    except RecursionError:
        raise CheckpointError(f"{STATE} nests too deeply") from None


# ------------------------------------------------------------------ plain data
def to_plain(tree: Any) -> Any:
    """The tree as plain data: flax state dicts of numpy arrays (on the host)."""
    import jax
    from flax import serialization

    state = serialization.to_state_dict(jax.device_get(tree))
    return _plain(state, "")


def _plain(x: Any, path: str) -> Any:
    if isinstance(x, dict):
        return {_key(k): _plain(v, f"{path}/{k}") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v, f"{path}/{i}") for i, v in enumerate(x)]
    # Leaves as exact builtin types: a subclass (an IntEnum, np.str_) would pickle as a
    # global, which restore refuses. Other numpy scalars (np.float64 is a float) go on
    # to become 0-d arrays.
    if x is None:
        return None
    if isinstance(x, str):
        return str.__str__(x)
    if isinstance(x, bool):
        return bool(x)
    if isinstance(x, (int, float)) and not isinstance(x, np.generic):
        return int.__int__(x) if isinstance(x, int) else float.__float__(x)
    arr = np.asarray(x)
    if arr.dtype == object:
        raise TypeError(f"checkpoint leaf {path or '/'} is not numeric data: {type(x).__name__}")
    if arr.dtype.name not in _DTYPES or arr.dtype.fields is not None or arr.dtype.kind not in "biufc":
        raise TypeError(
            f"checkpoint leaf {path or '/'} has dtype {arr.dtype}, which a checkpoint cannot hold "
            f"(allowed: {', '.join(_DTYPES)})"
        )
    return arr


def _key(k: Any) -> str:
    return str.__str__(k) if isinstance(k, str) else str.__str__(str(k))


def _encode(x: Any) -> Any:
    """A plain tree (from :func:`_plain`) with each array as its ``_ARRAY`` tuple."""
    if isinstance(x, dict):
        return {k: _encode(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_encode(v) for v in x]
    if isinstance(x, np.ndarray):
        name = x.dtype.name
        return (_ARRAY, name, [int(n) for n in x.shape], x.astype(np.dtype(_DTYPES[name]), copy=False).tobytes("C"))
    return x


def _decode(x: Any, path: tuple, seen: set) -> Any:
    """The inverse of :func:`_encode`, for a payload that may be hostile."""
    t = type(x)
    if t is dict or t is list or t is tuple:
        if len(path) >= _MAX_DEPTH:
            raise CheckpointError(f"{STATE} nests containers deeper than {_MAX_DEPTH} at {_where(path[:5])}/...")
        if id(x) in seen:  # save never shares a container: a cycle, or a DAG that would blow up
            raise CheckpointError(f"leaf {_where(path)} is a container already seen, which save never writes")
        seen.add(id(x))
    if t is dict:
        out = {}
        for k, v in x.items():
            if type(k) is not str:
                raise CheckpointError(f"at {_where(path)} a key is {type(k).__name__}, not str")
            out[k] = _decode(v, (*path, k), seen)
        return out
    if t is list:
        return [_decode(v, (*path, i), seen) for i, v in enumerate(x)]
    if t is tuple:
        return _decode_array(x, path)
    if x is None or t is bool or t is int or t is float or t is str:
        return x
    raise CheckpointError(f"leaf {_where(path)} is {t.__name__}, not checkpoint data")


def _decode_array(x: tuple, path: tuple) -> np.ndarray:
    where = _where(path)
    if len(x) != 4 or x[0] != _ARRAY:
        raise CheckpointError(f"leaf {where} is a tuple but not an encoded array")
    _, name, shape, raw = x
    if type(name) is not str or name not in _DTYPES:
        raise CheckpointError(f"leaf {where} has dtype {_show(name)}, not one a checkpoint may hold")
    if (
        type(shape) is not list
        or len(shape) > _MAX_NDIM
        or any(type(n) is not int or n < 0 or n > 2**62 for n in shape)
    ):
        raise CheckpointError(f"leaf {where} has shape {_show(shape)}, not a list of non-negative ints")
    if type(raw) is not bytes:
        raise CheckpointError(f"leaf {where} holds its data as {type(raw).__name__}, not bytes")
    dtype = np.dtype(_DTYPES[name])
    need = math.prod(shape) * dtype.itemsize
    if len(raw) != need:
        raise CheckpointError(f"leaf {where} holds {len(raw)} bytes, but shape {tuple(shape)} of {name} needs {need}")
    if name == "bool" and raw and int(np.frombuffer(raw, np.uint8).max()) > 1:
        raise CheckpointError(f"leaf {where} is a bool array with bytes other than 0 and 1")
    try:
        return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))  # a writable copy
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"leaf {where}: {_show(str(e))}") from None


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
    payload = pickle.dumps(_encode(to_plain(tree)), protocol=4)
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


def shape_template(init: Any, *args: Any) -> Any:
    """A :func:`restore` template for the tree ``init(*args)`` would return (a model's
    ``init``): zeros of its shapes and dtypes, traced with ``jax.eval_shape`` instead of
    computed, so a restore does not pay for an initialisation it overwrites (the
    autoencoder's took seconds, op by op)."""
    import jax

    return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), jax.eval_shape(init, *args))


def restore(directory: str | Path, step: int | None = None, template: Any = None) -> Any:
    """Load checkpoint ``step`` (default: the latest) of ``directory``.

    Without ``template`` returns the plain state dict; with one, a tree of the
    template's type with the stored values, after checking that every leaf's path,
    shape and dtype match.
    """
    folder = _folder(directory, step)
    meta = metadata(directory, int(folder.name))
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt in OLD_FORMATS:
        raise CheckpointError(
            f"checkpoint {folder} is in the old format {fmt!r}, which is no longer loaded: its payload pickles "
            "numpy arrays, and a crafted one can forge object pointers. Retrain: rerun the stage that wrote it "
            f"in a new workdir (or delete {folder.parent} and rerun it)"
        )
    if fmt != FORMAT:
        raise CheckpointError(f"checkpoint {folder}: unknown format {_show(ascii(fmt))}, expected {FORMAT!r}")
    payload = (folder / STATE).read_bytes()
    if hashlib.sha256(payload).hexdigest() != meta.get("sha256"):
        raise CheckpointError(
            f"checkpoint {folder}: {STATE} does not match the sha256 in {METADATA} (damaged or tampered)"
        )
    try:
        state = _load(payload)
    except CheckpointError as e:
        raise CheckpointError(f"checkpoint {folder}: {e}") from None
    if template is None:
        return state
    return fill(template, state, folder)


def fill(template: Any, state: Any, source: str | Path) -> Any:
    """``state`` (a plain restored dict, or part of one) as a tree of ``template``'s type,
    after checking that every leaf's path, shape and dtype match (:class:`CheckpointError`
    naming ``source`` otherwise)."""
    from flax import serialization

    expected = to_plain(template)
    _check_same(expected, state, "", Path(source))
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
