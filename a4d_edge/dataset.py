"""The affordance dataset format (``a4d.dataset/v1``), readable without torch.

A dataset is a folder::

    DATASET/
      dataset.json     {"format": "a4d.dataset/v1", "affordances": [...], "synthetic": bool, ...}
      images/...       object crops (PNG or JPEG, RGB, any size)
      labels.jsonl     one JSON object per line:
                       {"image": "images/obj0001_v0.png", "affordance": "movable",
                        "label": 0 | 1, "object_class": "mug", "object_id": "obj0001",
                        "split": "train" | "calib" | "test_A" | "test_B" | "test_C" | "test_D",
                        "margin": 0.12  (optional, the physics experiment's continuous value)}

Splits follow the paper's four settings: A seen object classes × seen affordances,
B unseen classes × seen affordances, C seen classes × unseen affordances, D unseen × unseen.
``calib`` holds seen classes × seen affordances on objects disjoint from ``train``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import UserInputError
from .fsutil import atomic_write_text
from .vocabulary import check_name

FORMAT = "a4d.dataset/v1"
SPLITS = ("train", "calib", "test_A", "test_B", "test_C", "test_D")
LABELS_FILE = "labels.jsonl"
META_FILE = "dataset.json"


class DatasetError(UserInputError):
    """A dataset file is malformed; the message names the file, the line and the field."""


@dataclass(frozen=True)
class Record:
    image: str
    affordance: str
    label: int
    object_class: str
    split: str
    object_id: str = ""
    margin: float | None = None

    def to_json(self) -> str:
        d = asdict(self)
        if d["margin"] is None:
            del d["margin"]
        return json.dumps(d, sort_keys=True)


_REQUIRED = {"image": str, "affordance": str, "label": int, "object_class": str, "split": str}


def parse_record(line: str, where: str) -> Record:
    try:
        d = json.loads(line)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(d, dict):
        raise DatasetError(f"{where}: expected a JSON object, got {type(d).__name__}")
    for key, typ in _REQUIRED.items():
        if key not in d:
            raise DatasetError(f"{where}: missing field {key!r}")
        v = d[key]
        if typ is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise DatasetError(f"{where}: field 'label' must be 0 or 1, got {v!r}")
        if typ is str and not isinstance(v, str):
            raise DatasetError(f"{where}: field {key!r} must be a string, got {v!r}")
    if d["label"] not in (0, 1):
        raise DatasetError(f"{where}: field 'label' must be 0 or 1, got {d['label']!r}")
    if d["split"] not in SPLITS:
        raise DatasetError(f"{where}: field 'split' is {d['split']!r}; expected one of {', '.join(SPLITS)}")
    try:
        check_name(d["affordance"])
    except ValueError as e:
        raise DatasetError(f"{where}: field 'affordance': {e}") from None
    img = d["image"]
    if os.path.isabs(img) or ".." in Path(img).parts:
        raise DatasetError(f"{where}: field 'image' must be a relative path inside the dataset, got {img!r}")
    margin = d.get("margin")
    if margin is not None and not isinstance(margin, (int, float)):
        raise DatasetError(f"{where}: field 'margin' must be a number, got {margin!r}")
    unknown = set(d) - set(_REQUIRED) - {"object_id", "margin"}
    if unknown:
        raise DatasetError(f"{where}: unknown field(s) {sorted(unknown)}")
    return Record(
        image=img, affordance=d["affordance"], label=int(d["label"]), object_class=d["object_class"],
        split=d["split"], object_id=str(d.get("object_id", "")),
        margin=None if margin is None else float(margin),
    )


@dataclass
class Dataset:
    root: Path
    meta: dict
    records: list[Record] = field(default_factory=list)

    @property
    def affordances(self) -> list[str]:
        return list(self.meta["affordances"])

    def split(self, *names: str) -> list[Record]:
        return [r for r in self.records if r.split in names]

    def image_path(self, rec: Record) -> Path:
        return self.root / rec.image


def load_dataset(root: str | os.PathLike, check_images: bool = True) -> Dataset:
    """Read and validate a dataset; every problem names the file and line."""
    root = Path(root)
    meta_path = root / META_FILE
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path}: missing (a dataset folder needs {META_FILE} and {LABELS_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{meta_path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{meta_path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if not isinstance(meta.get("affordances"), list) or not meta["affordances"]:
        raise DatasetError(f"{meta_path}: 'affordances' must be a non-empty list")
    labels_path = root / LABELS_FILE
    if not labels_path.is_file():
        raise DatasetError(f"{labels_path}: missing")
    records = []
    known = set(meta["affordances"])
    with labels_path.open() as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{labels_path}:{i}"
            rec = parse_record(line, where)
            if rec.affordance not in known:
                raise DatasetError(f"{where}: affordance {rec.affordance!r} is not listed in {META_FILE}")
            if check_images and not (root / rec.image).is_file():
                raise DatasetError(f"{where}: image {rec.image!r} does not exist")
            records.append(rec)
    if not records:
        raise DatasetError(f"{labels_path}: no records")
    return Dataset(root=root, meta=meta, records=records)


def write_meta(root: str | os.PathLike, meta: dict) -> None:
    meta = {"format": FORMAT, **meta}
    atomic_write_text(Path(root) / META_FILE, json.dumps(meta, indent=2, sort_keys=True) + "\n")


def append_records(root: str | os.PathLike, records: Iterable[Record]) -> None:
    """Append whole lines and fsync, so an interrupted writer never leaves half a line."""
    data = "".join(r.to_json() + "\n" for r in records)
    path = Path(root) / LABELS_FILE
    with path.open("a") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())

