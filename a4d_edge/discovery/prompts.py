"""Versioned prompt templates for the VLM oracle: data files, not code.

Why: the wording of a prompt changes what a VLM answers, so every stored answer names
the exact template that produced it (``ref`` = ``"name@version"``) and the texts live in
``a4d_edge/prompts/*.toml`` where they can be reviewed and versioned apart from the code.

Syntax: ``system`` and ``user`` are :class:`string.Template` texts — ``$name`` or
``${name}`` is a variable, ``$$`` a literal ``$``; braces are plain text, so JSON examples
need no escaping. ``variables`` in the file must list exactly the variables the texts use
(checked at load). :func:`render` refuses a missing or unknown variable; a variable
passed as ``None`` takes the file's ``[defaults]`` value; a list or tuple is joined with
``", "`` (``"none"`` when empty). Other tables of strings (e.g. ``[definitions]``) are
kept in :attr:`PromptTemplate.tables` for the caller.

Packaged templates are read with :mod:`importlib.resources`, so they work from a wheel.
"""

from __future__ import annotations

import hashlib
import re
import string
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from a4d_edge.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PACKAGE = "a4d_edge"
FOLDER = "prompts"

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_KNOWN_KEYS = {"name", "version", "description", "variables", "system", "user", "defaults"}

Value = str | Sequence[str] | None


class TemplateError(ConfigError):
    """A template file is inconsistent, or a render call's variables do not fit it."""


@dataclass(frozen=True)
class PromptTemplate:
    name: str
    version: int
    system: str
    user: str
    variables: tuple[str, ...]
    defaults: Mapping[str, str] = field(default_factory=dict)
    tables: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    description: str = ""
    source: str = ""

    @property
    def ref(self) -> str:
        """What the store records with each answer: ``"name@version"``."""
        return f"{self.name}@{self.version}"

    @property
    def digest(self) -> str:
        """Short hash of the texts: tells an edited-but-not-bumped file from the released one."""
        h = hashlib.sha256()
        for part in (self.system, "\0", self.user):
            h.update(part.encode())
        return h.hexdigest()[:16]


@dataclass(frozen=True)
class RenderedPrompt:
    system: str
    user: str
    ref: str


def template_variables(text: str) -> set[str]:
    """The ``$variables`` a :class:`string.Template` text uses; refuses a stray ``$``."""
    names: set[str] = set()
    for m in string.Template.pattern.finditer(text):
        if m.group("invalid") is not None:
            line = text[: m.start("invalid")].count("\n") + 1
            raise TemplateError(f"a '$' on line {line} starts no variable (write $$ for a dollar sign)")
        name = m.group("named") or m.group("braced")
        if name:
            names.add(name)
    return names


def _strings(value, where: str) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
        raise TemplateError(f"{where} must be a table of strings")
    return dict(value)


def parse_template(text: str, source: str = "<string>") -> PromptTemplate:
    """Build and check a template from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TemplateError(f"{source}: {e}") from None
    for key in ("name", "version", "system", "user", "variables"):
        if key not in data:
            raise TemplateError(f"{source}: missing key {key!r}")
    name, version = data["name"], data["version"]
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise TemplateError(f"{source}: name must be a snake_case word, got {name!r}")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise TemplateError(f"{source}: version must be an integer >= 1, got {version!r}")
    for key in ("system", "user", "description"):
        if key in data and not isinstance(data[key], str):
            raise TemplateError(f"{source}: {key} must be a string")
    declared = data["variables"]
    if not isinstance(declared, list) or not all(isinstance(v, str) for v in declared):
        raise TemplateError(f"{source}: variables must be a list of names")
    if len(set(declared)) != len(declared):
        raise TemplateError(f"{source}: variables lists a name twice: {declared}")
    try:
        used = template_variables(data["system"]) | template_variables(data["user"])
    except TemplateError as e:
        raise TemplateError(f"{source}: {e}") from None
    if used != set(declared):
        raise TemplateError(f"{source}: variables {sorted(declared)} do not match the ones the texts use "
                            f"{sorted(used)}")
    defaults = _strings(data.get("defaults", {}), f"{source}: [defaults]")
    stray = set(defaults) - set(declared)
    if stray:
        raise TemplateError(f"{source}: [defaults] names unknown variables {sorted(stray)}")
    tables: dict[str, dict[str, str]] = {}
    for key, value in data.items():
        if key in _KNOWN_KEYS:
            continue
        if not isinstance(value, dict):
            raise TemplateError(f"{source}: unknown key {key!r} (known: {sorted(_KNOWN_KEYS)}, or a table)")
        tables[key] = _strings(value, f"{source}: [{key}]")
    return PromptTemplate(name=name, version=version, system=data["system"], user=data["user"],
                          variables=tuple(declared), defaults=defaults, tables=tables,
                          description=data.get("description", ""), source=source)


def load_template_file(path: str | Path) -> PromptTemplate:
    """A template from a file (e.g. a prompt being tried out before it is packaged)."""
    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"prompt template {path} does not exist")
    return parse_template(path.read_text(encoding="utf-8"), str(path))


def available_templates() -> list[str]:
    """Names of the templates shipped in the package."""
    folder = resources.files(PACKAGE) / FOLDER
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_template(name: str) -> PromptTemplate:
    """A packaged template by name (``"propose"``), or a file when given a ``.toml`` path."""
    if name.endswith(".toml"):
        return load_template_file(name)
    if not _NAME_RE.match(name):
        raise TemplateError(f"prompt template name {name!r} is not a snake_case word")
    res = resources.files(PACKAGE) / FOLDER / f"{name}.toml"
    if not res.is_file():
        raise TemplateError(f"no packaged prompt template {name!r} (have: {', '.join(available_templates())})")
    t = parse_template(res.read_text(encoding="utf-8"), f"{PACKAGE}/{FOLDER}/{name}.toml")
    if t.name != name:
        raise TemplateError(f"{t.source}: file is named {name!r} but says name = {t.name!r}")
    return t


def _text(name: str, value: Value) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        return ", ".join(value) if value else "none"
    raise TemplateError(f"prompt variable {name!r} must be a string or a list of strings, got {type(value).__name__}")


def render(template: PromptTemplate, **variables: Value) -> RenderedPrompt:
    """Fill the template's variables; every declared one must be passed, nothing else."""
    missing = [v for v in template.variables if v not in variables]
    unknown = sorted(set(variables) - set(template.variables))
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {missing}")
        if unknown:
            parts.append(f"unknown {unknown}")
        raise TemplateError(f"prompt {template.ref}: {'; '.join(parts)} (it takes {list(template.variables)})")
    values: dict[str, str] = {}
    for name, value in variables.items():
        if value is None:
            if name not in template.defaults:
                raise TemplateError(f"prompt {template.ref}: variable {name!r} is None and has no default")
            value = template.defaults[name]
        values[name] = _text(name, value)
    return RenderedPrompt(system=string.Template(template.system).substitute(values),
                          user=string.Template(template.user).substitute(values), ref=template.ref)
