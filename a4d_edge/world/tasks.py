"""The task table: task text → the affordances the task needs (data in ``tasks.toml``).

Why: the simulator oracle stands in for the VLM during discovery, but cannot read a
task. The table tells it which affordances a task implies, so its proposals carry them
(labelled by physics) just as a VLM's would.

Matching, in order: (1) the normalised task equals a ``[[task]]`` text → that entry's
``needs``; (2) else every ``[[rule]]`` with one of its ``words`` in the task (whole words
or phrases; no stemming, the table lists the forms) adds its ``needs``, in table order,
without repeats; (3) else nothing. Normalising lower-cases, turns punctuation into spaces
and collapses runs of spaces. No numpy, no pybullet: cheap to import anywhere.
"""

from __future__ import annotations

import functools
import re
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import ConfigError
from ..vocabulary import check_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_NON_WORD = re.compile(r"[^a-z0-9]+")


def normalise_task(text: str) -> str:
    return " ".join(_NON_WORD.sub(" ", text.lower()).split())


@dataclass(frozen=True)
class TaskRule:
    words: tuple[str, ...]  # normalised words or phrases
    needs: tuple[str, ...]

    def matches(self, normalised: str) -> tuple[str, ...]:
        padded = f" {normalised} "
        return tuple(w for w in self.words if f" {w} " in padded)


@dataclass(frozen=True)
class TaskMatch:
    needs: tuple[str, ...]
    how: str  # "exact" | "keywords" | "none"
    matched: tuple[str, ...] = ()  # the table text, or the words that fired


@dataclass(frozen=True)
class TaskTable:
    version: int
    tasks: dict[str, tuple[str, ...]]  # normalised text → needs
    rules: tuple[TaskRule, ...]
    source: str = ""

    @property
    def ref(self) -> str:
        return f"tasks@{self.version}"

    @property
    def affordances(self) -> list[str]:
        """Every affordance name any task or rule can ask for."""
        names = {n for needs in self.tasks.values() for n in needs} | {n for r in self.rules for n in r.needs}
        return sorted(names)

    def match(self, task: str | None) -> TaskMatch:
        norm = normalise_task(task or "")
        if not norm:
            return TaskMatch((), "none")
        if norm in self.tasks:
            return TaskMatch(self.tasks[norm], "exact", (norm,))
        needs: list[str] = []
        fired: list[str] = []
        for rule in self.rules:
            words = rule.matches(norm)
            if words:
                fired.extend(w for w in words if w not in fired)
                needs.extend(n for n in rule.needs if n not in needs)
        if needs:
            return TaskMatch(tuple(needs), "keywords", tuple(fired))
        return TaskMatch((), "none")

    def needs(self, task: str | None) -> list[str]:
        """The affordances ``task`` needs (empty when the table does not know it)."""
        return list(self.match(task).needs)


def _needs(value, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(n, str) for n in value):
        raise ConfigError(f"{where}: needs must be a non-empty list of affordance names")
    try:
        return tuple(check_name(n) for n in value)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None


def parse_task_table(text: str, source: str = "<string>") -> TaskTable:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: {e}") from None
    unknown = set(data) - {"version", "task", "rule"}
    if unknown:
        raise ConfigError(f"{source}: unknown keys {sorted(unknown)} (known: version, task, rule)")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ConfigError(f"{source}: version must be an integer >= 1, got {version!r}")
    tasks: dict[str, tuple[str, ...]] = {}
    for i, entry in enumerate(data.get("task", [])):
        where = f"{source}: task[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"text", "needs"} or not isinstance(entry["text"], str):
            raise ConfigError(f"{where}: expected exactly text = \"...\" and needs = [...]")
        norm = normalise_task(entry["text"])
        if not norm:
            raise ConfigError(f"{where}: text is empty")
        if norm in tasks:
            raise ConfigError(f"{where}: task {entry['text']!r} is listed twice")
        tasks[norm] = _needs(entry["needs"], where)
    rules: list[TaskRule] = []
    for i, entry in enumerate(data.get("rule", [])):
        where = f"{source}: rule[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"words", "needs"}:
            raise ConfigError(f"{where}: expected exactly words = [...] and needs = [...]")
        words = entry["words"]
        if not isinstance(words, list) or not words or not all(isinstance(w, str) and normalise_task(w)
                                                                for w in words):
            raise ConfigError(f"{where}: words must be a non-empty list of words or phrases")
        rules.append(TaskRule(tuple(normalise_task(w) for w in words), _needs(entry["needs"], where)))
    return TaskTable(version=version, tasks=tasks, rules=tuple(rules), source=source)


def load_task_table(path: str | Path | None = None) -> TaskTable:
    """The packaged table (``a4d_edge/world/tasks.toml``), or the one at ``path``."""
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"task table {path} does not exist")
        return parse_task_table(path.read_text(encoding="utf-8"), str(path))
    return default_task_table()


@functools.lru_cache(maxsize=1)
def default_task_table() -> TaskTable:
    res = resources.files("a4d_edge.world") / "tasks.toml"
    return parse_task_table(res.read_text(encoding="utf-8"), "a4d_edge/world/tasks.toml")
