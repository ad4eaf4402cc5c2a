"""One interface for every oracle: propose affordances for a crop, label one affordance.

An oracle answers with plain dataclasses so the store can record everything it said
(raw reply, latency, tokens, cost) whatever kind it is. Failures are typed:
:class:`OracleUnavailable` means "ask again later" (timeout, 429, budget spent) and
:class:`OracleCannotAnswer` means "this oracle will never know" (the simulator does not
know an object id, the VLM reply was unusable after retries, a person skipped).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from a4d_edge.errors import A4DError

CONFIDENCES = ("high", "medium", "low")


class OracleError(A4DError):
    """Base of oracle failures."""


class OracleUnavailable(OracleError):
    """Transient: try the same question again later (timeout, rate limit, budget)."""


class OracleCannotAnswer(OracleError):
    """Final for this oracle and question: fall through to the next oracle."""


@dataclass(frozen=True)
class Crop:
    """What an oracle is shown: the JPEG crop and what the robot knew about it."""

    jpeg: bytes
    object_id: str | None = None
    task: str | None = None
    detector_label: str | None = None
    robot: str | None = None
    camera: str | None = None
    crop_id: int | None = None  # the store's id, when the crop is stored


@dataclass(frozen=True)
class Usage:
    """What one oracle call cost: wall time, tokens, money (in the provider's unit)."""

    latency_s: float = 0.0
    tokens_in: int = 0
    tokens_out: int = 0
    cost: float = 0.0
    attempts: int = 1


@dataclass(frozen=True)
class Proposal:
    """The generation answer: every base name plus extras, each 0/1, as the oracle said it."""

    affordances: dict[str, int]
    oracle: str
    raw: str | None = None
    usage: Usage = field(default_factory=Usage)
    template: str | None = None  # "<name>@<version>" of the prompt used


@dataclass(frozen=True)
class Label:
    """The labelling answer for one (crop, affordance), after the confidence gate."""

    affordance: str
    value: int  # 0 or 1, after the gate (low confidence → 0)
    confidence: str  # one of CONFIDENCES
    oracle: str
    evidence: str = ""
    raw_value: int | None = None  # the label before the gate
    details: dict = field(default_factory=dict)  # main_object, definition, evidence_for/against
    raw: str | None = None
    usage: Usage = field(default_factory=Usage)
    template: str | None = None

    def __post_init__(self) -> None:
        if self.value not in (0, 1):
            raise ValueError(f"label value must be 0 or 1, got {self.value!r}")
        if self.confidence not in CONFIDENCES:
            raise ValueError(f"confidence must be one of {CONFIDENCES}, got {self.confidence!r}")


def gate(raw_value: int, confidence: str) -> int:
    """The confidence gate: a low-confidence answer counts as 0."""
    return 0 if confidence == "low" else int(raw_value)


@runtime_checkable
class Oracle(Protocol):
    """``name`` identifies the oracle in the store (``simulator``, ``vlm:<model>``, ``human:<who>``)."""

    name: str

    def propose(self, crop: Crop, task: str | None, known: Sequence[str]) -> Proposal: ...

    def label(self, crop: Crop, affordance: str) -> Label: ...


class OracleChain:
    """Several oracles in order: the first that can answer does (e.g. simulator, then human)."""

    def __init__(self, oracles: Sequence[Oracle]):
        if not oracles:
            raise ValueError("an oracle chain needs at least one oracle")
        self.oracles = list(oracles)
        self.name = "+".join(o.name for o in self.oracles)
        # concurrent labellers only if every member takes them (the simulator and the human queue: one)
        self.concurrency = min(int(getattr(o, "concurrency", 1)) for o in self.oracles)

    def propose(self, crop: Crop, task: str | None, known: Sequence[str]) -> Proposal:
        return self._first(lambda o: o.propose(crop, task, known))

    def label(self, crop: Crop, affordance: str) -> Label:
        return self._first(lambda o: o.label(crop, affordance))

    def _first(self, ask: Callable[[Oracle], Any]) -> Any:
        last: OracleError | None = None
        unavailable = False
        for o in self.oracles:
            try:
                return ask(o)
            except OracleUnavailable as e:
                unavailable, last = True, e
            except OracleCannotAnswer as e:
                last = e
        if unavailable:
            raise OracleUnavailable(f"no oracle could answer now: {last}")
        raise OracleCannotAnswer(f"no oracle can answer: {last}")
