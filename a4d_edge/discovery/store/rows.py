"""The store's rows as dataclasses, and the names every table module shares."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import UserInputError
from ..oracles.base import Crop, Label, Usage

VOCAB_STATUSES = ("proposed", "accepted", "rejected", "base")
BUNDLE_STATUSES = ("candidate", "accepted", "rejected")
AUDIT = "audit"  # the reason of a crop forwarded at random while the robot was sure


class UnknownCrop(UserInputError):
    """No crop with that id (never stored, or evicted by retention meanwhile)."""

    def __init__(self, crop_id: int):
        super().__init__(f"no crop with id {crop_id} in the store")
        self.crop_id = crop_id


# ---------------------------------------------------------------- rows as dataclasses

@dataclass(frozen=True, eq=False)
class StoredCrop:
    """One stored uncertain crop with everything the robot said about it."""

    id: int
    sha256: str
    jpeg: bytes = field(repr=False)
    embedding: np.ndarray = field(repr=False)  # float32 [dim]
    robot: str
    camera: str
    seq: int
    stamp_ns: int
    received_ns: int
    object_id: int | str | None
    detector_label: str | None
    box: tuple[int, int, int, int]
    task: str | None
    names: tuple[str, ...]
    probs: tuple[float, ...]
    uncertain: tuple[bool, ...]
    bundle_id: str | None
    bundle_version: int | None
    bundle_kind: str | None
    encoder: str | None
    reason: str | None = None  # why the robot forwarded it: uncertain, requested or audit

    @property
    def dim(self) -> int:
        return int(self.embedding.shape[0])

    @property
    def object_key(self) -> str:
        """The object id as a string, ``crop<id>`` when the robot had none (datasets, splits)."""
        return f"crop{self.id}" if self.object_id is None or self.object_id == "" else str(self.object_id)

    def prob_of(self, affordance: str) -> float | None:
        """The robot's calibrated probability for ``affordance``, if its bundle had that axis."""
        try:
            return self.probs[self.names.index(affordance)]
        except ValueError:
            return None

    def to_oracle_crop(self) -> Crop:
        """What an oracle is shown."""
        return Crop(jpeg=self.jpeg, object_id=None if self.object_id is None else str(self.object_id),
                    task=self.task, detector_label=self.detector_label, robot=self.robot,
                    camera=self.camera, crop_id=self.id)


@dataclass(frozen=True)
class StoredProposal:
    id: int
    crop_id: int
    oracle: str
    affordances: dict[str, int]
    raw: str | None
    template: str | None
    usage: Usage
    created_ns: int


@dataclass(frozen=True)
class StoredLabel:
    id: int
    crop_id: int
    affordance: str
    value: int
    raw_value: int | None
    confidence: str
    oracle: str
    evidence: str
    details: dict
    raw: str | None
    template: str | None
    usage: Usage
    who: str | None
    created_ns: int

    def as_label(self) -> Label:
        return Label(affordance=self.affordance, value=self.value, confidence=self.confidence,
                     oracle=self.oracle, evidence=self.evidence, raw_value=self.raw_value,
                     details=dict(self.details), raw=self.raw, usage=self.usage, template=self.template)


@dataclass(frozen=True)
class VocabEntry:
    name: str
    antonym: str | None
    status: str
    provenance: dict = field(default_factory=dict)
    created_ns: int = 0
    updated_ns: int = 0


@dataclass(frozen=True)
class StoredBundle:
    bundle_id: str
    lineage: str
    version: int
    parent_version: int | None
    status: str
    learner: str | None
    affordances: list[str]
    figures: dict
    packed: bytes | None  # None when listed without bytes
    created_ns: int
    updated_ns: int
