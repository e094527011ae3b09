"""TOML files into frozen, validated dataclasses.

Every config in the project (scenes in ``envs/``, recipes in ``train/``) is a tree of
frozen dataclasses. :func:`from_dict` builds one from plain data and checks it: an
unknown key, a missing required key, a wrong type or an out-of-range value raises
:class:`ConfigError` naming the file, the dotted key and what was expected.

Ranges and choices are declared next to the field::

    width: int = field(default=64, metadata=bounds(8, 1024))
    direction: str = field(default="radial", metadata=choices("radial", "fixed"))

A dataclass may define ``_check(self) -> str | None`` for checks that span several
fields; the returned message becomes a ``ConfigError``. A class attribute ``_removed``,
``{key: why}``, names keys taken out of the schema: one in the data is refused with its why.

A file may start from another: ``base = "other.toml"`` at its top, then only what
differs (:func:`read_toml`). ``train/paper_1se_1000.toml``, for one, is ``paper_1se.toml`` with
its test scenes moved.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or dict that does not match its schema."""


def bounds(lo: float | None = None, hi: float | None = None) -> dict:
    """Field metadata: the value (or each element of a tuple) must lie in [lo, hi]."""
    return {"bounds": (lo, hi)}


def choices(*options: str) -> dict:
    """Field metadata: the value must be one of ``options``."""
    return {"choices": options}


def _where(source: str | None, key: str) -> str:
    return f"{source}: '{key}'" if source else f"'{key}'"


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "nothing"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(value: Any, tp: Any, key: str, source: str | None) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it in that type."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{_where(source, key)} must be a table, got {value!r}")
        return _build(tp, value, key + ".", source)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key, source)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{_where(source, key)} must be {_type_name(tp)}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_where(source, key)} must be {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{_where(source, key)} must be {_type_name(tp)}, got {len(value)} items: {value!r}")
        return tuple(_convert(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_where(source, key)} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_where(source, key)} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_where(source, key)} must be a number, got {value!r}")
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{_where(source, key)} must be a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_where(source, key)} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp!r} for {key}")  # a bug in the schema


def _check_meta(value: Any, meta: typing.Mapping, key: str, source: str | None) -> None:
    if "bounds" in meta:
        lo, hi = meta["bounds"]
        items = value if isinstance(value, tuple) else (value,)
        for v in items:
            if v is None:
                continue
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                lo_s = "-inf" if lo is None else lo
                hi_s = "inf" if hi is None else hi
                raise ConfigError(f"{_where(source, key)} must lie in [{lo_s}, {hi_s}], got {value!r}")
    if "choices" in meta and isinstance(value, tuple):  # a list of choices: each must be one
        bad = [v for v in value if v not in meta["choices"]]
        if bad or len(set(value)) != len(value):
            raise ConfigError(
                f"{_where(source, key)} must list distinct values among {', '.join(map(repr, meta['choices']))}, "
                f"got {list(value)!r}"
            )
    elif "choices" in meta and value not in meta["choices"]:
        raise ConfigError(
            f"{_where(source, key)} must be one of {', '.join(map(repr, meta['choices']))}, got {value!r}"
        )


def _build(cls: type[T], data: dict, prefix: str, source: str | None) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    removed = sorted(set(data) & set(getattr(cls, "_removed", {})) - set(fields))
    if removed:  # a key taken out of the schema: say so, not just "not a known key"
        raise ConfigError(f"{_where(source, prefix + removed[0])} {cls._removed[removed[0]]}")
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{_where(source, prefix + unknown[0])} is not a known key; expected one of: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, f in fields.items():
        key = prefix + name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{_where(source, key)} is required ({_type_name(hints[name])})")
            continue
        value = _convert(data[name], hints[name], key, source)
        _check_meta(value, f.metadata, key, source)
        kwargs[name] = value
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        msg = check()
        if msg:
            where = f"{source}: " if source else ""
            raise ConfigError(f"{where}{prefix.rstrip('.') or 'config'}: {msg}")
    return obj


def from_dict(cls: type[T], data: dict, source: str | None = None) -> T:
    """Build and validate the dataclass ``cls`` from ``data``; ``source`` names the file."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source or 'config'} must be a table, got {type(data).__name__}")
    return _build(cls, data, "", source)


BASE_KEY = "base"  # a file's top-level key naming the file it starts from (read_toml)


def _merge(base: dict, over: dict) -> dict:
    """``base`` updated by ``over``: tables key by key, at every depth; any other value replaces."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def read_toml(path: str | Path) -> dict:
    """The plain data of the TOML file ``path``, its ``base`` resolved.

    A file may start with ``base = "other.toml"`` (relative to its own folder): it then
    holds only what differs from that file. Each of its tables updates the base's table of
    the same name key by key, at every depth, and any other value (a number, a string, a
    list) replaces the base's. A base may name a base of its own; a cycle is an error.
    A variant cannot unset a key its base sets (TOML has no null): it can only give another
    value.
    """
    return _read(Path(path), ())[0]


MAX_BASE_CHAIN = 32  # files in one base chain: recipes use two or three
MAX_CONFIG_BYTES = 1 << 20


def _read(path: Path, chain: tuple[Path, ...]) -> tuple[dict, list[Path]]:
    """``(data, files)``: :func:`read_toml`'s data, and the files it came from, ``path`` first."""
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    if len(chain) >= MAX_BASE_CHAIN:
        raise ConfigError(f"{path}: a chain of more than {MAX_BASE_CHAIN} base files; expected a short one")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: {path.stat().st_size} bytes, more than a config file may hold ({MAX_CONFIG_BYTES})")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (TOML files are UTF-8): byte {e.start}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{path}: arrays or tables nested too deeply") from None
    if BASE_KEY not in data:
        return data, [path]
    base = data.pop(BASE_KEY)
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: '{BASE_KEY}' must be the path of another TOML file, got {base!r}")
    chain = (*chain, path.resolve())
    base_path = (path.parent / base).resolve()
    if not base_path.is_file():
        raise ConfigError(
            f"{path}: '{BASE_KEY}' is {base!r}, but {base_path} does not exist; expected the path of another "
            "TOML file, relative to this file's folder"
        )
    if base_path in chain:
        names = " -> ".join(str(p) for p in (*chain, base_path))
        raise ConfigError(
            f"{path}: '{BASE_KEY}' makes a cycle: {names}; expected a chain that ends in a file without one"
        )
    base_data, files = _read(base_path, chain)
    return _merge(base_data, data), [path, *files]


def read_json(path: str | Path, what: str) -> Any:
    """A JSON file the project wrote (a recipe.json, a stage report), or a ConfigError that says
    which file and why: bad JSON or UTF-8, an int of more digits than Python converts, deep nesting."""
    try:
        return json.loads(Path(path).read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:
        raise ConfigError(f"{path} ({what}) is damaged: {str(e)[:200]}; restore it, or use a new --workdir") from None


def load_toml(cls: type[T], path: str | Path) -> T:
    """Read the TOML file ``path`` (its ``base`` resolved, :func:`read_toml`) into the
    validated dataclass ``cls``. An error in a file with a base names the chain of files, any
    of which may hold the bad key."""
    data, files = _read(Path(path), ())
    source = str(path) if len(files) == 1 else f"{path} (with its base {' -> '.join(str(f) for f in files[1:])})"
    return from_dict(cls, data, source=source)


def to_dict(obj: Any) -> Any:
    """The plain-data form of a config (tuples become lists), for JSON and hashing."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    return obj


def config_hash(obj: Any) -> str:
    """A short stable hash of a config's content (sha256 of its canonical JSON)."""
    blob = json.dumps(to_dict(obj), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
