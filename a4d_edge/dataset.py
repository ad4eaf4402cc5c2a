"""The affordance dataset format (``a4d.dataset/v1``), readable without torch.

A dataset is a folder::

    DATASET/
      dataset.json     {"format": "a4d.dataset/v1", "affordances": [...], "synthetic": bool,
                        "split_letters": "paper", ...}
      images/...       object crops (PNG or JPEG, RGB, any size)
      labels.jsonl     one JSON object per line:
                       {"image": "images/obj0001_v0.png", "affordance": "movable",
                        "label": 0 | 1, "object_class": "mug", "object_id": "obj0001",
                        "split": "train" | "calib" | "test_A" | "test_B" | "test_C" | "test_D",
                        "margin": 0.12  (optional, the physics experiment's continuous value)}

Splits carry the letters of the paper's Table 1 (A4D, CoRL 2026 preprint): A seen object
classes × seen affordances, B seen classes × unseen affordances, C unseen classes × seen
affordances, D unseen × unseen. ``calib`` holds seen classes × seen affordances on objects
disjoint from ``train``.

Datasets written before the letters were fixed called unseen classes × seen affordances
``test_B`` and seen classes × unseen affordances ``test_C``. A dataset.json without
``"split_letters": "paper"`` is therefore checked against its own ``seen_classes`` /
``seen_affordances`` lists: the old naming is read with B and C swapped back (and a
warning), a folder whose lists cannot tell is refused with what to add.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import UserInputError
from .fsutil import atomic_write_text
from .vocabulary import check_name

FORMAT = "a4d.dataset/v1"
# The settings of the paper's Table 1: seen/unseen classes × seen/unseen affordances (README, "Dataset format").
TEST_SPLITS = ("test_A", "test_B", "test_C", "test_D")
SPLITS = ("train", "calib", *TEST_SPLITS)
LABELS_FILE = "labels.jsonl"
META_FILE = "dataset.json"
SPLIT_LETTERS = "paper"  # dataset.json's marker: test_B/test_C carry the paper's letters
# What each test split holds: (object class seen, affordance seen).
SETTING_OF_SPLIT = {"test_A": (True, True), "test_B": (True, False), "test_C": (False, True), "test_D": (False, False)}

log = logging.getLogger("a4d_edge.dataset")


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
    warn_if_incomplete(root, meta)
    return Dataset(root=root, meta=meta, records=_paper_letters(meta, records, meta_path))


def warn_if_incomplete(root: Path, meta: dict) -> bool:
    """A WARNING naming the fix when dataset.json says ``complete: false`` (an unfinished generate); True then."""
    if meta.get("complete", True) is not False:
        return False
    done, total = meta.get("objects_done", "?"), meta.get("objects", "?")
    log.warning("%s: dataset.json says complete: false (%s of %s objects written: the generating run was "
                "interrupted), so what is trained, calibrated or measured on it misses objects; finish it by "
                "running the same `a4d-edge world generate --out %s ...` again (it resumes)", root, done, total, root)
    return True


def record_setting(rec: Record, meta: dict) -> tuple[bool, bool] | None:
    """(class seen, affordance seen) of a record from dataset.json's lists; None if they do not say."""
    def seen(value: str, seen_key: str, unseen_key: str) -> bool | None:
        if value in meta.get(seen_key, ()):
            return True
        if value in meta.get(unseen_key, ()):
            return False
        return None

    c = seen(rec.object_class, "seen_classes", "unseen_classes")
    a = seen(rec.affordance, "seen_affordances", "unseen_affordances")
    return None if c is None or a is None else (c, a)


def _paper_letters(meta: dict, records: list[Record], where: os.PathLike) -> list[Record]:
    """Records with the paper's letters: checked when dataset.json can tell, old naming mapped."""
    lettered = [r for r in records if r.split in ("test_B", "test_C")]
    if not lettered:
        return records
    verdicts = set()
    for r in lettered:
        s = record_setting(r, meta)
        if s is None:
            verdicts.add("unknown")
        elif s == SETTING_OF_SPLIT[r.split]:
            verdicts.add("paper")
        elif s == SETTING_OF_SPLIT["test_C" if r.split == "test_B" else "test_B"]:
            verdicts.add("legacy")
        else:
            verdicts.add("wrong")
    marked = meta.get("split_letters") == SPLIT_LETTERS
    if verdicts == {"paper"} or (marked and "unknown" in verdicts and verdicts <= {"paper", "unknown"}):
        meta["split_letters"] = SPLIT_LETTERS
        return records
    if verdicts == {"legacy"} and not marked:
        log.warning("%s: written before the split letters were fixed (test_B held unseen classes × seen "
                    "affordances, test_C seen classes × unseen affordances); read with the paper's letters. "
                    "Regenerate it to drop this warning.", where)
        meta["split_letters"] = SPLIT_LETTERS
        meta["split_letters_mapped_from"] = "pre-paper naming (test_B and test_C swapped)"
        swap = {"test_B": "test_C", "test_C": "test_B"}
        return [dataclasses.replace(r, split=swap[r.split]) if r.split in swap else r for r in records]
    if not marked and verdicts <= {"unknown", "paper", "legacy"}:
        raise DatasetError(f"{where}: cannot tell which setting letters test_B and test_C use (dataset.json has no "
                           f'"split_letters" and its seen/unseen class and affordance lists do not cover every '
                           f'record). With the paper\'s letters (test_B = seen classes × unseen affordances, test_C = '
                           f'unseen classes × seen affordances) add "split_letters": "{SPLIT_LETTERS}"; otherwise '
                           "rename test_B ↔ test_C in labels.jsonl, or regenerate the dataset")
    raise DatasetError(f"{where}: test_B/test_C records contradict dataset.json's seen/unseen lists "
                       f"({', '.join(sorted(verdicts))}): test_B must hold seen classes × unseen affordances and "
                       "test_C unseen classes × seen affordances")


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

