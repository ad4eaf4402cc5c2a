"""Crops and their scores: intake (one crop or a group commit), retention, the label queue's order."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from hashlib import sha256
from typing import Any

import numpy as np

from ...errors import A4DError, InputKind, InputRejected
from .base import StoreBase, bump, replayed
from .rows import StoredCrop, UnknownCrop

log = logging.getLogger("a4d_edge.discovery.store")

_JPEG_MAGIC = b"\xff\xd8\xff"
_CROP_COLS = ("id, sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, object_id, "
              "detector_label, box, task, bundle_id, bundle_version, bundle_kind, encoder, reason")
_INSERT_CROP = ("INSERT INTO crops (sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, "
                "object_id, detector_label, box, task, bundle_id, bundle_version, bundle_kind, encoder, reason) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")


class CropsMixin(StoreBase):
    @replayed
    def add_crop(self, jpeg: bytes, meta: dict, embedding: np.ndarray, received_ns: int) -> tuple[int, bool]:
        """Store one uncertain crop (``meta``: the validated ``a4d.uncertain/v1`` attachment).

        Returns ``(crop_id, is_new)``; a JPEG already stored (same sha256) returns the
        existing id and ``False`` without writing. Returns only after COMMIT. Raises
        :class:`InputRejected` (``bad_crop``) for content that cannot be stored.
        """
        values, scores = self._crop_insert(bytes(jpeg), meta, embedding, received_ns)
        with self._write() as c:
            crop_id, new = self._insert_crop(c, values, scores)
            if new and self.max_crops is not None:
                self._evict(c, self.max_crops, keep=crop_id)
        return crop_id, new

    def _insert_crop(self, c: Any, values: tuple, scores: list[tuple[str, float, int]]) -> tuple[int, bool]:
        """Inside a write: the crop's id and whether it is new (idempotent on its JPEG's sha256, across peers)."""
        hit = c.execute("SELECT id FROM crops WHERE sha256 = ?", (values[0],)).fetchone()
        if hit is not None:
            return int(hit[0]), False
        crop_id = self._db.insert_new(c, _INSERT_CROP, values, "sha256")
        if crop_id is None:  # another peer committed the same crop meanwhile
            return int(c.execute("SELECT id FROM crops WHERE sha256 = ?", (values[0],)).fetchone()[0]), False
        c.executemany("INSERT INTO crop_scores (crop_id, idx, name, prob, uncertain) VALUES (?, ?, ?, ?, ?)",
                      [(crop_id, k, n, p, u) for k, (n, p, u) in enumerate(scores)])
        return crop_id, True

    @replayed
    def add_crops(self, crops: Sequence[tuple[bytes, dict, np.ndarray, int]]
                  ) -> list[tuple[int, bool] | InputRejected]:
        """Store several crops in ONE transaction (a group commit): ``(jpeg, meta, embedding, received_ns)`` each.

        Per crop, in order: ``(crop_id, is_new)`` as :meth:`add_crop` returns it (a JPEG already
        stored, or earlier in the same group, is not new), or the :class:`InputRejected` that
        refused it (nothing of it is written). Returns only after COMMIT; an error rolls the whole
        group back and raises. Retention runs once per group and never evicts a crop of the group.
        """
        out: list[tuple[int, bool] | InputRejected] = []
        rows: list[tuple[int, tuple, list[tuple[str, float, int]]]] = []
        for i, (jpeg, meta, embedding, received_ns) in enumerate(crops):
            try:
                rows.append((i, *self._crop_insert(bytes(jpeg), meta, embedding, received_ns)))
                out.append((0, False))
            except InputRejected as e:
                out.append(e)
        if not rows:
            return out
        if self._db.shared:  # peers committing overlapping groups take the rows' locks in one order: no deadlock
            rows.sort(key=lambda r: r[1][0])
        for attempt in range(3):
            got: dict[int, tuple[int, bool]] = {}
            first_new: int | None = None
            try:
                with self._write() as c:
                    for i, values, scores in rows:
                        crop_id, new = self._insert_crop(c, values, scores)
                        got[i] = (crop_id, new)
                        if new and (first_new is None or crop_id < first_new):
                            first_new = crop_id
                    if self.max_crops is not None and first_new is not None:
                        self._evict_older(c, self.max_crops, first_new)
                break
            except self._db.transient_errors:  # a deadlock or a serialisation failure: the group again
                if attempt == 2:
                    raise
                log.debug("group commit of %d crops retried", len(rows), exc_info=True)
        for i, res in got.items():
            out[i] = res
        return out

    def _crop_insert(self, jpeg: bytes, meta: dict, embedding: np.ndarray, received_ns: int
                     ) -> tuple[tuple, list[tuple[str, float, int]]]:
        """The crops row's values (sha256 first) and its scores; :class:`InputRejected` (``bad_crop``)."""
        if not jpeg.startswith(_JPEG_MAGIC):
            raise InputRejected(InputKind.BAD_CROP, "crop bytes are not a JPEG")
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.ndim != 1 or emb.shape[0] == 0 or not np.all(np.isfinite(emb)):
            raise InputRejected(InputKind.BAD_CROP, f"embedding must be a finite 1-D vector, got shape {emb.shape}")
        row, scores = _crop_row(meta)
        values = (sha256(jpeg).hexdigest(), jpeg, emb.astype("<f4").tobytes(), int(emb.shape[0]), row["robot"],
                  row["camera"], row["seq"], row["stamp_ns"], int(received_ns), self._db.object_id(row["object_id"]),
                  row["detector_label"], row["box"], row["task"], row["bundle_id"], row["bundle_version"],
                  row["bundle_kind"], row["encoder"], row["reason"])
        return values, scores

    def _evict_older(self, c: Any, max_crops: int, first_kept: int) -> None:
        """Retention for a group: as :meth:`_evict`, among crops older than the group's first."""
        self._evict_where(c, max_crops, "id < ?", first_kept)

    def _evict(self, c: Any, max_crops: int, keep: int) -> None:
        self._evict_where(c, max_crops, "id != ?", keep)

    def _evict_where(self, c: Any, max_crops: int, spare: str, arg: int) -> None:
        """The oldest crops over ``max_crops``, unlabelled ones first, among those matching ``spare``."""
        excess = int(c.execute("SELECT count(*) FROM crops").fetchone()[0]) - max_crops
        if excess <= 0:
            return
        ids = [r[0] for r in c.execute(
            f"SELECT id FROM crops c WHERE {spare} AND NOT EXISTS (SELECT 1 FROM labels l WHERE l.crop_id = c.id) "
            "ORDER BY id LIMIT ?", (arg, excess))]
        if len(ids) < excess:
            ids += [r[0] for r in c.execute(
                f"SELECT id FROM crops c WHERE {spare} AND EXISTS (SELECT 1 FROM labels l WHERE l.crop_id = c.id) "
                "ORDER BY id LIMIT ?", (arg, excess - len(ids)))]
        c.executemany("DELETE FROM crops WHERE id = ?", [(i,) for i in ids])
        bump(c, "evicted_crops", len(ids))
        self.evicted += len(ids)
        log.debug("evicted %d crops (max_crops=%d)", len(ids), max_crops)

    def crop(self, crop_id: int) -> StoredCrop:
        """One crop with its JPEG and embedding; :class:`UnknownCrop` if absent."""
        got = self._load([int(crop_id)])
        if not got:
            raise UnknownCrop(int(crop_id))
        return got[0]

    @replayed
    def _load(self, ids: list[int]) -> list[StoredCrop]:
        with self._read() as c:
            return load_crops(c, ids)

    def has_crop(self, crop_id: int) -> bool:
        with self._lock:
            return self._conn.execute("SELECT 1 FROM crops WHERE id = ?", (int(crop_id),)).fetchone() is not None

    def crop_ids(self, *, robot: str | None = None, unlabelled_for: str | None = None,
                 limit: int | None = None, newest_first: bool = False) -> list[int]:
        """Ids of stored crops (oldest first unless ``newest_first``), filtered like :meth:`crops`."""
        where: list[str] = []
        args: list[Any] = []
        if robot is not None:
            where.append("c.robot = ?")
            args.append(robot)
        if unlabelled_for is not None:
            where.append("NOT EXISTS (SELECT 1 FROM labels l WHERE l.crop_id = c.id AND l.affordance = ?)")
            args.append(unlabelled_for)
        sql = "SELECT c.id FROM crops c" + (" WHERE " + " AND ".join(where) if where else "")
        sql += " ORDER BY c.id" + (" DESC" if newest_first else "")
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            return [int(r[0]) for r in self._conn.execute(sql, args)]

    def crops(self, *, robot: str | None = None, unlabelled_for: str | None = None, limit: int | None = None,
              newest_first: bool = False) -> Iterator[StoredCrop]:
        """Iterate crops one at a time (the lock is not held between items; evicted ones are skipped)."""
        for crop_id in self.crop_ids(robot=robot, unlabelled_for=unlabelled_for, limit=limit,
                                     newest_first=newest_first):
            got = self._load([crop_id])
            if got:
                yield got[0]

    @replayed
    def crops_to_label(self, affordance: str, limit: int | None = None) -> list[StoredCrop]:
        """Crops with no label for ``affordance``, most informative first.

        Crops whose robot had that axis come first, by |prob − 0.5| ascending (the ones the
        robot was least sure of); then crops without it, newest first.
        """
        sql = ("SELECT c.id FROM crops c LEFT JOIN crop_scores s ON s.crop_id = c.id AND s.name = ? "
               "WHERE NOT EXISTS (SELECT 1 FROM labels l WHERE l.crop_id = c.id AND l.affordance = ?) "
               "GROUP BY c.id ORDER BY min(s.prob) IS NULL, abs(min(s.prob) - 0.5), c.id DESC")
        args: list[Any] = [affordance, affordance]
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._read() as c:
            ids = [int(r[0]) for r in c.execute(sql, args)]
            return load_crops(c, ids)

    def crops_to_propose(self, oracle: str | None = None, limit: int | None = None) -> list[int]:
        """Ids of crops no oracle (or not ``oracle``) has proposed affordances for, newest first."""
        sql = "SELECT c.id FROM crops c WHERE NOT EXISTS (SELECT 1 FROM proposals p WHERE p.crop_id = c.id"
        args: list[Any] = []
        if oracle is not None:
            sql += " AND p.oracle = ?"
            args.append(oracle)
        sql += ") ORDER BY c.id DESC"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            return [int(r[0]) for r in self._conn.execute(sql, args)]

    def affordances_seen(self) -> list[str]:
        """Every affordance name some robot's bundle scored on a stored crop."""
        with self._lock:
            return [r[0] for r in self._conn.execute("SELECT DISTINCT name FROM crop_scores ORDER BY name")]


def _crop_row(meta: dict) -> tuple[dict, list[tuple[str, float, int]]]:
    """The crop columns from an uncertain attachment; InputRejected if a field is missing or inconsistent."""
    try:
        names = [str(n) for n in meta["names"]]
        probs = [float(p) for p in meta["probs"]]
        unc = [int(bool(u)) for u in meta["uncertain"]]
        box = [int(v) for v in meta["box"]]
        bundle = meta.get("bundle") or {}
        row = {
            "robot": str(meta["robot"]), "camera": str(meta["camera"]), "seq": int(meta["seq"]),
            "stamp_ns": int(meta["stamp_ns"]), "object_id": meta.get("object_id"),
            "detector_label": meta.get("detector_label"), "box": json.dumps(box), "task": meta.get("task"),
            "bundle_id": bundle.get("id"), "bundle_version": bundle.get("version"), "bundle_kind": bundle.get("kind"),
            "encoder": meta.get("encoder"), "reason": str(meta.get("reason") or "uncertain"),
        }
    except (KeyError, TypeError, ValueError) as e:
        raise InputRejected(InputKind.BAD_CROP, f"uncertain metadata: {type(e).__name__}: {e}") from None
    if not (len(names) == len(probs) == len(unc)) or len(box) != 4:
        raise InputRejected(InputKind.BAD_CROP, "names, probs and uncertain differ in length, or box is not 4 numbers")
    if row["object_id"] is not None and not isinstance(row["object_id"], (int, str)):
        raise InputRejected(InputKind.BAD_CROP, f"object_id must be an int, a string or null, got {row['object_id']!r}")
    return row, list(zip(names, probs, unc, strict=True))


def load_crops(c: Any, ids: list[int]) -> list[StoredCrop]:
    """Crops in the order of ``ids`` (missing ones left out)."""
    out = []
    for crop_id in ids:
        r = c.execute(f"SELECT {_CROP_COLS} FROM crops WHERE id = ?", (crop_id,)).fetchone()
        if r is None:
            continue
        scores = c.execute("SELECT name, prob, uncertain FROM crop_scores WHERE crop_id = ? ORDER BY idx",
                           (crop_id,)).fetchall()
        emb = np.frombuffer(r[3], dtype="<f4").astype(np.float32)
        if emb.shape[0] != r[4]:
            raise A4DError(f"crop {crop_id}: stored embedding has {emb.shape[0]} floats, dim says {r[4]}")
        out.append(StoredCrop(
            id=r[0], sha256=r[1], jpeg=bytes(r[2]), embedding=emb, robot=r[5], camera=r[6], seq=r[7], stamp_ns=r[8],
            received_ns=r[9], object_id=r[10], detector_label=r[11], box=tuple(json.loads(r[12])), task=r[13],
            names=tuple(s[0] for s in scores), probs=tuple(float(s[1]) for s in scores),
            uncertain=tuple(bool(s[2]) for s in scores), bundle_id=r[14], bundle_version=r[15], bundle_kind=r[16],
            encoder=r[17], reason=r[18]))
    return out


def require_crop(c: Any, crop_id: int) -> None:
    if c.execute("SELECT 1 FROM crops WHERE id = ?", (int(crop_id),)).fetchone() is None:
        raise UnknownCrop(int(crop_id))
