"""Config as data: nested dataclasses loaded from TOML, every key overridable.

``--set train.epochs=3 --set 'zenoh.connect=["tcp/127.0.0.1:7447"]'``: a value is parsed
as TOML (lists, numbers, booleans, quoted strings) and falls back to a plain string.
Values are checked against the dataclass field types, and unknown keys are errors: a
typo in a robot's config should stop it at start, not be ignored silently.
"""

from __future__ import annotations

import dataclasses
import difflib
import sys
import types
import typing
from pathlib import Path

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def parse_value(text: str):
    """A --set value: TOML if it parses, else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(data: dict, assignment: str) -> None:
    key, sep, value = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set expects key=value, got {assignment!r}")
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {key}: {p} is not a table")
    node[parts[-1]] = parse_value(value.strip())


def apply_overrides(data: dict, overrides) -> dict:
    for assignment in overrides or []:
        apply_override(data, assignment)
    return data


def coerce(tp, value, where: str):
    """Check/convert a TOML value to a dataclass field type (the subset configs use)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return coerce(inner[0], value, where)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        items = [coerce(args[0] if args else typing.Any, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {str(k): coerce(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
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


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from ``data``, refusing unknown keys by name."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where or 'config'}: unknown keys {sorted(unknown)}{did_you_mean(unknown, names)} "
                          f"(known: {sorted(names)})")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    data = {k: _over_default(fields[k], v) for k, v in data.items()}
    kwargs = {k: coerce(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or 'config'}: {e}") from None


def did_you_mean(unknown: typing.Iterable[str], known: typing.Iterable[str]) -> str:
    """``"; did you mean 'epochs'?"`` for the unknown keys that are close to a known one (difflib), else ``""``."""
    known = sorted(known)
    unknown = sorted(unknown)
    pairs = [(k, m[0]) for k in unknown if (m := difflib.get_close_matches(k, known, n=1, cutoff=0.6))]
    if not pairs:
        return ""
    if len(unknown) == 1:
        return f"; did you mean {pairs[0][1]!r}?"
    return "; did you mean " + ", ".join(f"{m!r} for {k!r}" for k, m in pairs) + "?"


def _over_default(f: dataclasses.Field, value: typing.Any) -> typing.Any:
    """A partial table for a nested dataclass field overrides that field's own default, key by key.

    Without this, ``--set model.weights=…`` on a config whose ``model`` defaults to
    ``ModelSpec(arch="a4d-small-cnn")`` would build a ``ModelSpec`` from the class's defaults
    and silently change the architecture.
    """
    if not isinstance(value, dict) or f.default_factory is dataclasses.MISSING:
        return value
    default = f.default_factory()
    if not dataclasses.is_dataclass(default) or isinstance(default, type):
        return value
    as_dict = dataclasses.asdict(default)
    return {**{g.name: as_dict[g.name] for g in dataclasses.fields(default) if g.init}, **value}


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: {e}") from None


def load_config(cls, path: str | Path | None = None, overrides=None):
    """TOML file (optional) + ``--set`` overrides → a checked ``cls``."""
    data = read_toml(path) if path is not None else {}
    return from_dict(cls, apply_overrides(data, overrides), "")
