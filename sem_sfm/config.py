"""Configuration: frozen dataclasses, strict loading, presets, and recording.

Every stage of sem-sfm is configured by a frozen dataclass whose fields carry their
defaults and a comment saying what they mean. Configs are built from dictionaries with
:func:`from_dict`, which rejects unknown keys (a misspelled key is an error, never silently
ignored) and recurses into nested dataclasses. Every output a stage writes records the
configuration that made it (:func:`write_config_json` beside the output, and
:func:`config_hash` / JSON attributes in h5 files), so a changed setting is never served
from a stale cache.

Example::

    @dataclass(frozen=True)
    class PairsConfig:
        mode: str = "exhaustive"   # exhaustive | sequential | file
        overlap: int = 10          # sequential: neighbours on each side

    conf = from_dict(PairsConfig, {"mode": "sequential"})
    from_dict(PairsConfig, {"mod": "x"})   # ConfigError: unknown key 'mod'
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration is malformed: unknown key, wrong type, unknown preset."""


def _field_types(cls) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # pragma: no cover - forward refs that cannot resolve
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert JSON-like ``value`` to the annotated type ``tp`` (dataclasses, tuples, scalars)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, _where=where)
    if origin is typing.Union or (origin is not None and str(origin) == "types.UnionType"):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: value {value!r} does not match {tp}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            out = [_coerce(v, a, where) for v, a in zip(value, args)]
        else:
            a = args[0] if args else Any
            out = [_coerce(v, a, where) for v in value]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: Mapping[str, Any] | None = None, *, _where: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``; unknown keys raise :class:`ConfigError`.

    Missing keys take the documented defaults. Nested dataclass fields accept nested mappings
    (partial: only the given keys change).
    """
    data = dict(data or {})
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    prefix = f"{_where}." if _where else ""
    if unknown:
        raise ConfigError(
            f"unknown key(s) for {cls.__name__}: {', '.join(prefix + u for u in unknown)} "
            f"(known: {', '.join(sorted(names))})"
        )
    types = _field_types(cls)
    kwargs = {}
    for k, v in data.items():
        tp = types.get(k, Any)
        if dataclasses.is_dataclass(tp) and isinstance(v, Mapping):
            f = names[k]
            base = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
            if base is not None:
                v = _deep_merge(to_dict(base), v)  # nested factories' values survive
        kwargs[k] = _coerce(v, tp, prefix + k)
    return cls(**kwargs)


def replace(conf: T, **changes: Any) -> T:
    """Like :func:`dataclasses.replace` but strict and recursive: ``replace(c, model={"s0": 8})``."""
    return from_dict(type(conf), _deep_merge(to_dict(conf), changes))


def _deep_merge(a: dict, b: Mapping) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out[k] = to_dict(v)
        else:
            out[k] = v
    return out


def to_dict(conf: Any) -> dict[str, Any]:
    """JSON-ready dictionary of a (nested) config dataclass; tuples become lists."""

    def conv(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(conf)


def to_json(conf: Any) -> str:
    """Canonical JSON (sorted keys) of a config: what is stored in outputs and hashed."""
    return json.dumps(to_dict(conf) if dataclasses.is_dataclass(conf) else conf, sort_keys=True)


def config_hash(conf: Any) -> str:
    """Short stable hash of a config, used as a cache key."""
    return hashlib.sha1(to_json(conf).encode()).hexdigest()[:16]


def write_config_json(path: str | os.PathLike, conf: Any, **extra: Any) -> Path:
    """Write ``{"config": ..., **extra}`` to ``path`` atomically and return the path."""
    path = Path(path)
    payload = {"config": to_dict(conf) if dataclasses.is_dataclass(conf) else conf, **extra}
    atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=True) + "\n")
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write text to ``path`` via a temporary file and ``os.replace`` (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Presets(dict):
    """Named configs of one dataclass. ``PRESETS.get_conf("fast", overrides)`` is strict."""

    def __init__(self, cls: type, presets: Mapping[str, Mapping[str, Any]]):
        super().__init__(presets)
        self.cls = cls
        for name, d in presets.items():  # validate at import: a bad preset is a bug
            from_dict(cls, d)

    def get_conf(self, name: str = "default", overrides: Mapping[str, Any] | None = None):
        if name not in self:
            raise ConfigError(f"unknown preset {name!r} for {self.cls.__name__} (known: {', '.join(self)})")
        return from_dict(self.cls, _deep_merge(dict(self[name]), overrides or {}))
