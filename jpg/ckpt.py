"""Checkpoints: orbax's layout and commit protocol, with a payload that is data only.

Layout::

    DIR/<step>/state.pkl       the tree as plain data (see "Payload" below)
    DIR/<step>/metadata.json   {"step", "sha256" of state.pkl, "format", "time", "user": ...}

A save writes into a temporary sibling ``DIR/.tmp-<step>-<random>-<pid>``, fsyncs both
files and the folder, then renames it into place (over an existing step: an atomic
exchange on Linux): a crash at any point leaves either the old checkpoint or the new one,
never half of one. Leftovers of a crashed save are removed by the next save when their
process is dead. The step just saved is the newest: higher steps are stale and removed,
and only the newest ``keep`` steps are kept.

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
as hostile: its opcodes must be data opcodes, at most ``_MAX_OPCODES``, with lengths that
fit in the file, the unpickler refuses every global (numpy's included), extension code
and persistent id, and each array is rebuilt with ``np.frombuffer`` from an allowed dtype
after checking that its bytes match its shape. Anything else is a :class:`CheckpointError`:
a hostile file can at worst give wrong numbers, never run code or forge object pointers.
The old format ``jpg-ckpt-1`` (pickled numpy arrays, whose dtype state could forge
pointers) is refused. Restoring into a ``template`` checks every leaf's path, shape and
dtype and names the first that differs.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pickle
import pickletools
import re
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from jpg import files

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
_MAX_OPCODES = 100_000  # numbers live in arrays: the shipped checkpoints have 119-449 opcodes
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
    try:
        s = x if isinstance(x, str) and x.isprintable() else ascii(x)
    except ValueError:  # an int of more digits than Python converts (sys.get_int_max_str_digits)
        s = f"<{type(x).__name__} too large to show>"
    return s if len(s) <= limit else s[:limit] + "..."


def _where(path: tuple) -> str:
    return _show("/" + "/".join(str(p) for p in path), 200)


class _DataOnlyUnpickler(pickle._Unpickler):
    """An unpickler that builds plain data only: every global and persistent id is refused.

    Extension codes (EXT1/2/4) are refused too: the registered ones resolve through
    :meth:`find_class`, unregistered ones are an error already. It is pickle's Python
    unpickler, so that a dict's keys are checked before they are inserted: int keys that all
    hash alike would cost quadratic time to insert."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def find_class(self, module: str, name: str):
        raise CheckpointError(
            f"refusing to load {_show(module)}.{_show(name)}: a checkpoint holds only data, "
            "it may name no class or function (numpy's included)"
        )

    def persistent_load(self, pid):
        raise CheckpointError(f"refusing to load persistent id {_show(pid)}: a checkpoint holds only data")

    def _keys_are_str(self, keys) -> None:
        for k in keys:
            if type(k) is not str:
                raise CheckpointError(f"{STATE}: a key is {type(k).__name__}, not str (refused before insertion)")

    def load_setitem(self):
        value = self.stack.pop()
        key = self.stack.pop()
        self._keys_are_str((key,))
        self.stack[-1][key] = value

    def load_setitems(self):
        items = self.pop_mark()
        self._keys_are_str(items[0::2])
        d = self.stack[-1]
        for i in range(0, len(items), 2):
            d[items[i]] = items[i + 1]

    dispatch[pickle.SETITEM[0]] = load_setitem
    dispatch[pickle.SETITEMS[0]] = load_setitems


def _scan(payload: bytes) -> None:
    """Refuse a payload with any opcode but data, a length past its end, or bytes after STOP.

    Runs before the unpickler, which would otherwise allocate what a length declares
    before finding the file too short."""
    stop = None
    try:
        for count, (op, arg, pos) in enumerate(pickletools.genops(payload)):
            if count >= _MAX_OPCODES:  # refused before anything is built (a million empty lists: seconds, 270 MB)
                raise CheckpointError(f"{STATE} holds more than {_MAX_OPCODES:,} pickle opcodes, unlike any checkpoint")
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
        return _decode(data, (), set(), [len(payload)])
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


def _decode(x: Any, path: tuple, seen: set, budget: list[int]) -> Any:
    """The inverse of :func:`_encode`, for a payload that may be hostile. ``budget[0]``: the
    array bytes it may still copy out. Their total may not exceed the payload's size, which
    bounds the memory a small file can ask for: one ``bytes`` object named by many arrays
    through the pickle memo would otherwise be copied once per name (a 1 MB file cost 1 GiB)."""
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
            out[k] = _decode(v, (*path, k), seen, budget)
        return out
    if t is list:
        return [_decode(v, (*path, i), seen, budget) for i, v in enumerate(x)]
    if t is tuple:
        return _decode_array(x, path, budget)
    if x is None or t is bool or t is int or t is float or t is str:
        return x
    raise CheckpointError(f"leaf {_where(path)} is {t.__name__}, not checkpoint data")


def _decode_array(x: tuple, path: tuple, budget: list[int]) -> np.ndarray:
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
    budget[0] -= len(raw)
    if budget[0] < 0:
        raise CheckpointError(
            f"leaf {where}: the arrays' bytes add up to more than {STATE} holds (one bytes object named "
            "by several arrays, which save never writes)"
        )
    if name == "bool" and raw and int(np.frombuffer(raw, np.uint8).max()) > 1:
        raise CheckpointError(f"leaf {where} is a bool array with bytes other than 0 and 1")
    try:
        return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))  # a writable copy
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"leaf {where}: {_show(str(e))}") from None


# -------------------------------------------------------------------- writing
_fsync_dir = files.fsync_dir
_STEP = re.compile(r"[0-9]+")  # a step folder's name: ASCII digits only ("²".isdigit() is true)


def steps(directory: str | Path) -> list[int]:
    """The complete checkpoints' steps in ``directory``, ascending. An overwrite that a kill
    cut between its two renames (the platform without an atomic exchange) is finished here."""
    d = Path(directory)
    if not d.is_dir():
        return []
    _recover(d)
    out = []
    for p in d.iterdir():
        if _STEP.fullmatch(p.name) and p.is_dir() and (p / STATE).is_file() and (p / METADATA).is_file():
            out.append(int(p.name))
    return sorted(out)


def _recover(d: Path) -> None:
    """An old checkpoint moved aside (``.tmp-old-<step>-<pid>-*``) whose step folder is gone
    goes back to its place: the overwrite that moved it died before the new one landed."""
    for old in d.glob(".tmp-old-*"):
        m = re.fullmatch(r"\.tmp-old-([0-9]+)-.+", old.name)
        pid = files.owner(old)
        if m and not (d / m.group(1)).exists() and (pid is None or pid == os.getpid() or not files.pid_alive(pid)):
            try:
                os.replace(old, d / m.group(1))
            except OSError:
                pass


def latest_step(directory: str | Path) -> int | None:
    """The newest complete checkpoint's step, or None when there is none."""
    s = steps(directory)
    return s[-1] if s else None


_exchange = files.exchange  # module-level, so that a test can take it away


def _remove(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def save(directory: str | Path, step: int, tree: Any, metadata: dict | None = None, keep: int = 3) -> Path:
    """Save ``tree`` as checkpoint ``step`` of ``directory``; return its folder.

    ``metadata`` (JSON-serialisable) is stored beside it and returned by :func:`metadata`.
    The step just written is the newest: steps above it (stale, from a run that got further
    before it was restarted) are removed, and of the rest only the newest ``keep`` are kept.
    Overwriting a step swaps the folders in one rename where the platform can (Linux), so
    there is no moment without a checkpoint of that step. Only temporary folders of this
    process or of dead ones are cleaned up, never another live process's.
    """
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"step must be a non-negative integer, got {step!r}")
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    step = int(step)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    _recover(d)
    files.remove_stale(d, ".tmp-*")  # a crashed save's leftovers (a dead process's, or ours)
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
    tag = files.tmp_tag()
    tmp = d / f".tmp-{step}-{tag}"
    tmp.mkdir()
    files.write_synced(tmp / STATE, payload)
    files.write_synced(tmp / METADATA, blob)
    _fsync_dir(tmp)
    final = d / str(step)
    if final.is_symlink() or final.is_file():
        final.unlink()
    if final.exists():
        if _exchange(tmp, final):  # tmp now holds the old checkpoint
            shutil.rmtree(tmp, ignore_errors=True)
        else:  # move the old one aside first; a kill in between is undone by _recover
            old = d / f".tmp-old-{step}-{tag}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    _fsync_dir(d)
    for p in d.iterdir():  # stale steps above this one, whether complete or not, and symlinks
        if _STEP.fullmatch(p.name) and int(p.name) > step:
            _remove(p)
    have = steps(d)  # ascending, ending with this step
    for s in have[: max(0, len(have) - keep)]:
        _remove(d / str(s))
    _fsync_dir(d)
    return final


# -------------------------------------------------------------------- reading
MAX_METADATA_BYTES = 1 << 20  # a metadata.json is a few kB; a larger one is refused unread


def metadata(directory: str | Path, step: int | None = None) -> dict:
    """The metadata of checkpoint ``step`` (default: the latest), once it is proven to
    describe its ``state.pkl``: the file's size equals the recorded ``bytes`` (compared
    before reading it) and its sha256 the recorded one. No field of a metadata file is used
    before that. A malformed one is a :class:`CheckpointError`."""
    return _verified(_folder(directory, step))[0]


def _verified(folder: Path) -> tuple[dict, bytes]:
    """``(metadata, payload)`` of a checkpoint folder, checked as :func:`metadata` says."""
    path = folder / METADATA
    try:
        size = path.stat().st_size
        if size > MAX_METADATA_BYTES:
            raise CheckpointError(f"checkpoint {folder}: {METADATA} is {size} bytes, more than {MAX_METADATA_BYTES}")
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except CheckpointError:
        raise
    except OSError as e:
        raise CheckpointError(f"checkpoint {folder}: unreadable {METADATA}: {e}") from None
    except UnicodeDecodeError:
        raise CheckpointError(f"checkpoint {folder}: {METADATA} is not UTF-8 text") from None
    except RecursionError:
        raise CheckpointError(f"checkpoint {folder}: {METADATA} nests too deeply") from None
    except ValueError as e:  # bad JSON, or an int of more digits than Python converts
        raise CheckpointError(f"checkpoint {folder}: {METADATA} is not valid JSON: {_show(str(e))}") from None
    if type(meta) is not dict:
        raise CheckpointError(f"checkpoint {folder}: {METADATA} holds {type(meta).__name__}, not an object")
    fmt = meta.get("format")
    if fmt in OLD_FORMATS:
        raise CheckpointError(
            f"checkpoint {folder} is in the old format {fmt!r}, which is no longer loaded: its payload pickles "
            "numpy arrays, and a crafted one can forge object pointers. Retrain: rerun the stage that wrote it "
            f"in a new workdir (or delete {folder.parent} and rerun it)"
        )
    if fmt != FORMAT:
        raise CheckpointError(f"checkpoint {folder}: unknown format {_show(ascii(fmt))}, expected {FORMAT!r}")
    n, digest = meta.get("bytes"), meta.get("sha256")
    if type(n) is not int or n < 0 or type(digest) is not str or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise CheckpointError(f"checkpoint {folder}: {METADATA} lacks a valid 'bytes' and 'sha256' of {STATE}")
    if type(meta.get("step")) is not int or str(meta["step"]) != folder.name:
        raise CheckpointError(f"checkpoint {folder}: {METADATA}'s step {_show(meta.get('step'))} is not its folder's")
    if type(meta.get("user", {})) is not dict:
        raise CheckpointError(f"checkpoint {folder}: {METADATA}'s 'user' is not an object")
    state = folder / STATE
    try:
        actual = state.stat().st_size
        if actual != n:
            raise CheckpointError(
                f"checkpoint {folder}: {STATE} is {actual} bytes, its {METADATA} says {n} (damaged or tampered)"
            )
        payload = state.read_bytes()
    except OSError as e:
        raise CheckpointError(f"checkpoint {folder}: unreadable {STATE}: {e}") from None
    if hashlib.sha256(payload).hexdigest() != digest:
        raise CheckpointError(
            f"checkpoint {folder}: {STATE} does not match the sha256 in {METADATA} (damaged or tampered)"
        )
    meta.setdefault("user", {})
    return meta, payload


def is_number(x: Any, lo: float = -math.inf, hi: float = math.inf) -> bool:
    """A finite int or float (never a bool) in [lo, hi]: for checking metadata fields."""
    return type(x) in (int, float) and math.isfinite(x) and lo <= x <= hi


def is_numbers(x: Any, n: int | None = None, lo: float = -math.inf, hi: float = math.inf, most: int = 1 << 16) -> bool:
    """A list of :func:`is_number` values (``n`` of them, when given; at most ``most``)."""
    return type(x) is list and (n is None or len(x) == n) and len(x) <= most and all(is_number(v, lo, hi) for v in x)


def require(ok: bool, directory: str | Path, key: str, expected: str, value: Any) -> None:
    """A :class:`CheckpointError` naming a metadata field unless ``ok``."""
    if not ok:
        raise CheckpointError(f"checkpoint {directory}: metadata field {key!r} is {_show(value)}; expected {expected}")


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
    _, payload = _verified(folder)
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
