"""The affordance vocabulary: names, antonyms and the text prompts that become axes."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from .errors import UserInputError

# Base vocabulary with the antonyms of the public A4D code.
BASE_ANTONYMS: dict[str, str] = {
    "graspable": "slippery",
    "movable": "anchored",
    "stackable": "wobbly",
    "supportable": "fragile",
    "liftable": "heavy",
    "rollable": "fixed",
    "openable": "sealed",
    "containable": "solid",
}
BASE_AFFORDANCES: tuple[str, ...] = tuple(BASE_ANTONYMS)

# Affordances the project knows beyond the base eight (discovered ones join at run time).
KNOWN_EXTRAS: dict[str, str] = {
    "traversable": "blocking",
}

PROMPT_TEMPLATE = "a photo of an object that is {word}"

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]{1,40}$")


def check_name(name: str) -> str:
    """Affordance keys are snake_case words; refuse anything else early."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise UserInputError(f"affordance name {name!r} is not a snake_case word (a-z, 0-9, _)")
    return name


def antonym_of(name: str) -> str:
    check_name(name)
    if name in BASE_ANTONYMS:
        return BASE_ANTONYMS[name]
    if name in KNOWN_EXTRAS:
        return KNOWN_EXTRAS[name]
    return "not " + name.replace("_", " ")


@dataclass(frozen=True)
class AffordancePrompt:
    """One axis's two prompts: the affordance end (λ = 1) and the antonym end (λ = 0)."""

    name: str
    positive: str
    negative: str

    @classmethod
    def default(cls, name: str, template: str = PROMPT_TEMPLATE) -> AffordancePrompt:
        return cls(
            name=check_name(name),
            positive=template.format(word=name.replace("_", " ")),
            negative=template.format(word=antonym_of(name)),
        )

    def to_dict(self) -> dict:
        return {"name": self.name, "positive": self.positive, "negative": self.negative}

    @classmethod
    def from_dict(cls, d: dict) -> AffordancePrompt:
        return cls(name=check_name(d["name"]), positive=str(d["positive"]), negative=str(d["negative"]))


@dataclass
class Vocabulary:
    prompts: list[AffordancePrompt] = field(default_factory=list)

    @classmethod
    def from_names(cls, names, template: str = PROMPT_TEMPLATE) -> Vocabulary:
        names = list(names)
        if len(set(names)) != len(names):
            raise UserInputError(f"duplicate affordance names in {names}")
        return cls([AffordancePrompt.default(n, template) for n in names])

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.prompts]
