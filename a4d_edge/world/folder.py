"""The one reader of world folders: each object's done-marker in ``progress.jsonl`` and its crops.

Why one reader: the world's writers (``world generate`` in :mod:`a4d_edge.world.generate`,
``world render`` in :mod:`a4d_edge.world.pretrain_world`) append one marker line per
finished object *after* its images, and a folder may be read while it is still being
written (the foundation trainer's ``refresh``) or after a kill tore the last line. Every
reader therefore skips the same lines: a line without its newline (being written, or
torn) and a line that is not a JSON object with an ``object_id``; an object marked twice
counts once (its first marker). The writers trim the skipped lines when they resume.

A marker holds ``object_id``, ``index`` (the object's number, its seeds derive from it),
``role`` (train / calib / test / unseen / pretrain), ``spec`` (the
:class:`~a4d_edge.world.catalogue.ObjectSpec` as a dict) and, in a labelled world,
``labels`` (affordance → [label, margin] from the physics tests). The object's crops are
``images/<object_id>_<view>.png``. Standard library only: reading a folder needs no pybullet.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PROGRESS_FILE = "progress.jsonl"
IMAGES_DIR = "images"


def progress_path(root: str | Path) -> Path:
    return Path(root) / PROGRESS_FILE


def is_world(root: str | Path) -> bool:
    """``root`` was written by a world writer (it has the markers file)."""
    return progress_path(root).is_file()


def parse_markers(text: str) -> tuple[list[dict[str, Any]], str]:
    """(the markers of ``text``, one per object in file order; ``text`` without its skipped lines)."""
    markers: list[dict[str, Any]] = []
    seen: set[str] = set()
    kept: list[str] = []
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n"):
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(d, dict) or "object_id" not in d:
            continue
        kept.append(line)
        if d["object_id"] not in seen:
            seen.add(d["object_id"])
            markers.append(d)
    return markers, "".join(kept)


def read_markers(root: str | Path) -> list[dict[str, Any]]:
    """The done-markers of a world folder (empty when it has none yet)."""
    path = progress_path(root)
    if not path.is_file():
        return []
    return parse_markers(path.read_text())[0]


def crop_files(root: str | Path) -> dict[str, list[str]]:
    """Object id → its crops (``images/<name>.png``, relative to ``root``), sorted by name."""
    files: dict[str, list[str]] = {}
    for p in sorted((Path(root) / IMAGES_DIR).glob("*.png")):
        files.setdefault(p.stem.rsplit("_", 1)[0], []).append(f"{IMAGES_DIR}/{p.name}")
    return files


@dataclass(frozen=True)
class WorldObject:
    """One finished object of a world folder."""

    root: Path
    object_id: str
    index: int
    role: str | None
    spec: dict[str, Any]                  # ObjectSpec.to_dict(); object_spec() builds the spec
    labels: dict[str, list[Any]]          # affordance → [label, margin]; empty in an unlabelled world
    images: tuple[str, ...]               # crops relative to root

    @property
    def object_type(self) -> str:
        return str(self.spec["object_type"])

    def image_paths(self) -> list[Path]:
        return [self.root / im for im in self.images]

    def object_spec(self) -> Any:
        """The :class:`~a4d_edge.world.catalogue.ObjectSpec` (imports the catalogue: numpy, no pybullet)."""
        from .catalogue import ObjectSpec

        return ObjectSpec.from_dict(self.spec)

    def label(self, affordance: str) -> int:
        return int(self.labels[affordance][0])


def world_objects(root: str | Path, roles: Iterable[str] | None = None) -> list[WorldObject]:
    """The finished objects of a world folder (``roles`` None: every role), in marker order.

    Raises ``FileNotFoundError`` naming the markers file when ``root`` is not a world folder.
    """
    root = Path(root)
    path = progress_path(root)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: not a world folder (a4d-edge world generate / render)")
    wanted = None if roles is None else set(roles)
    files = crop_files(root)
    out = []
    for m in read_markers(root):
        if wanted is not None and m.get("role") not in wanted:
            continue
        out.append(WorldObject(root=root, object_id=str(m["object_id"]), index=int(m["index"]), role=m.get("role"),
                               spec=dict(m["spec"]), labels=dict(m.get("labels") or {}),
                               images=tuple(files.get(m["object_id"], ()))))
    return out
