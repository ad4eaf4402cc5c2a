"""Config as data: nested dataclasses loaded from TOML, every key overridable. The one loader.

Every command that reads a config file (``train``, ``run``, ``discover``, ``pretrain``, the
discovery console's ``[console]`` table) goes through :func:`load_config`:

- ``--set train.epochs=3 --set 'zenoh.connect=["tcp/127.0.0.1:7447"]'``: a value is parsed as
  TOML (lists, numbers, booleans, quoted strings) and falls back to a plain string;
- values are checked against the dataclass field types, and unknown keys are errors: a typo in
  a robot's config should stop it at start, not be ignored silently;
- a field declared with :func:`path_field` holds a file path (or a list of them): a relative
  path written in a config file is taken relative to that file's folder, so a config and its
  keys can move together; a ``--set`` path stays relative to the working directory, like any
  command-line path. A URL (``scheme://…``) is left as it is.

Standard library only: the lean robot install imports this module.
"""

from __future__ import annotations

import dataclasses
import difflib
import sys
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")

# The metadata key that marks a dataclass field as a file path (or a list of file paths).
PATH = "a4d.config.path"


def path_field(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field holding a file path or a list of them, resolved against the config file's folder.

    ``model: str = path_field("models/default/model.onnx")``,
    ``trusted_keys: list[str] = path_field(default_factory=list)``.
    """
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={PATH: True})
    return dataclasses.field(default=default, metadata={PATH: True})


def parse_value(text: str) -> Any:
    """A --set value: TOML if it parses, else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(data: dict[str, Any], assignment: str) -> None:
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


def apply_overrides(data: dict[str, Any], overrides: Iterable[str] | None) -> dict[str, Any]:
    for assignment in overrides or []:
        apply_override(data, assignment)
    return data


def coerce(tp: Any, value: Any, where: str) -> Any:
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
        return from_dict(typing.cast(Any, tp), value, where)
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


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys by name."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(typing.cast(Any, cls))}
    names = set(fields)
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where or 'config'}: unknown keys {sorted(unknown)}{did_you_mean(unknown, names)} "
                          f"(known: {sorted(names)})")
    data = {k: _over_default(fields[k], v) for k, v in data.items()}
    kwargs = {k: coerce(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or 'config'}: {e}") from None


def did_you_mean(unknown: Iterable[str], known: Iterable[str]) -> str:
    """``"; did you mean 'epochs'?"`` for the unknown keys that are close to a known one (difflib), else ``""``."""
    known_ = sorted(known)
    unknown_ = sorted(unknown)
    pairs = [(k, m[0]) for k in unknown_ if (m := difflib.get_close_matches(k, known_, n=1, cutoff=0.6))]
    if not pairs:
        return ""
    if len(unknown_) == 1:
        return f"; did you mean {pairs[0][1]!r}?"
    return "; did you mean " + ", ".join(f"{m!r} for {k!r}" for k, m in pairs) + "?"


def _over_default(f: dataclasses.Field[Any], value: Any) -> Any:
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


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: {e}") from None


def _dataclass_of(tp: Any) -> Any:
    """The dataclass a field type holds directly, in an ``X | None`` or in a ``list[X]``; else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType or origin in (list, tuple):
        return next((a for a in map(_dataclass_of, typing.get_args(tp)) if a is not None), None)
    return None


def resolve_paths(cls: type[Any], data: dict[str, Any], base: Path) -> dict[str, Any]:
    """``data`` (a raw TOML table for ``cls``) with every :func:`path_field` value that is relative made
    relative to ``base``; nested tables and lists of tables are followed through their dataclass types.
    Values of the wrong type are left for :func:`from_dict` to refuse by name."""

    def fix(p: Any) -> Any:
        if not isinstance(p, str) or not p or "://" in p or Path(p).is_absolute():
            return p
        return str(base / p)

    hints = typing.get_type_hints(cls)
    out = dict(data)
    for f in dataclasses.fields(cls):
        if f.name not in out:
            continue
        value = out[f.name]
        if f.metadata.get(PATH):
            out[f.name] = [fix(p) for p in value] if isinstance(value, list) else fix(value)
            continue
        inner = _dataclass_of(hints[f.name])
        if inner is None:
            continue
        if isinstance(value, dict):
            out[f.name] = resolve_paths(inner, value, base)
        elif isinstance(value, list):
            out[f.name] = [resolve_paths(inner, v, base) if isinstance(v, dict) else v for v in value]
    return out


def load_config(cls: type[T], path: str | Path | None = None, overrides: Iterable[str] | None = None) -> T:
    """TOML file (optional) + ``--set`` overrides → a checked ``cls``.

    Relative :func:`path_field` values in the file are taken relative to the file's folder;
    ``--set`` values are applied after that, so their paths are relative to the working directory.
    """
    data: dict[str, Any] = {}
    if path is not None:
        data = resolve_paths(cls, read_toml(path), Path(path).resolve().parent)
    return from_dict(cls, apply_overrides(data, overrides), "")


def config_table(cfg: Any) -> dict[str, Any]:
    """A config dataclass as the TOML table :func:`load_config` reads back into an equal object.

    Fields that are not set (``None``: their default) are left out, as TOML has no null; fields
    that are not constructor arguments are left out too.
    """

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: plain(v) for f in dataclasses.fields(value) if f.init
                    and (v := getattr(value, f.name)) is not None}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items() if v is not None}
        if isinstance(value, Path):
            return str(value)
        return value

    table = plain(cfg)
    if not isinstance(table, dict):
        raise TypeError(f"config_table expects a dataclass instance, got {type(cfg).__name__}")
    return table


def write_config(cfg: Any, path: str | Path) -> Path:
    """``cfg`` written as a TOML file that ``--config`` (:func:`load_config`) reads back into an equal object.

    Relative paths in ``cfg`` would be read back relative to the file's folder: write absolute ones.
    Needs ``tomli-w`` (the ``train`` and ``sim`` extras, which the commands that write configs need anyway).
    """
    from .extras import require

    tomli_w = require("tomli_w", "writing a config file", extra="sim")
    path = Path(path)
    path.write_text(tomli_w.dumps(config_table(cfg)))
    return path
