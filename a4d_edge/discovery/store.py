"""The discovery peer's crash-safe SQLite store: crops, proposals, labels, vocabulary, bundles, acks.

Everything the peer learns from costs something (a robot's bandwidth, an oracle's money,
a person's time), so every event is committed before it is acknowledged: ``add_crop``,
``add_label`` … return only after ``COMMIT``, one transaction per event, in WAL mode with
``synchronous=FULL`` so a committed row survives the process being killed (``kill -9``)
or the machine losing power.

Concurrency: one connection per store object, opened with ``check_same_thread=False``
and guarded by a re-entrant lock, so any thread may call any method; writes inside the
process are serialised by the lock and never see ``database is locked``. Other processes
(the peer and an ``a4d-edge label`` session on the same file) are serialised by SQLite:
writers take the lock up front (``BEGIN IMMEDIATE``) and wait up to ``busy_timeout_s``.

Schema versions live in ``PRAGMA user_version``; :data:`MIGRATIONS` is applied in order
at open, each migration in its own transaction. A file written by a newer version of the
code is refused (:class:`~a4d_edge.errors.UserInputError`) rather than guessed at.
See ``docs/discovery.md``.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from hashlib import sha256
from pathlib import Path
from typing import Any

import numpy as np

from .. import schema as S
from ..errors import A4DError, InputRejected, UserInputError
from ..vocabulary import check_name
from .oracles.base import CONFIDENCES, Crop, Label, Proposal, Usage

log = logging.getLogger("a4d_edge.discovery.store")

APPLICATION_ID = 0x41344445  # "A4DE": marks the file as a discovery store
VOCAB_STATUSES = ("proposed", "accepted", "rejected", "base")
BUNDLE_STATUSES = ("candidate", "accepted", "rejected")
_HOUR_NS = 3_600_000_000_000
_JPEG_MAGIC = b"\xff\xd8\xff"

# Ordered migrations: MIGRATIONS[i] takes a file from user_version i to i + 1. Never edit
# a released entry; append a new one.
MIGRATIONS: list[list[str]] = [
    # 1: the event tables.
    [
        f"PRAGMA application_id = {APPLICATION_ID}",
        # AUTOINCREMENT: an evicted crop's id is never reused, so "crop<id>" stays unambiguous.
        """CREATE TABLE crops (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            sha256 TEXT NOT NULL UNIQUE,
            jpeg BLOB NOT NULL,
            embedding BLOB NOT NULL,          -- little-endian float32
            dim INTEGER NOT NULL CHECK (dim > 0),
            robot TEXT NOT NULL,
            camera TEXT NOT NULL,
            seq INTEGER NOT NULL,
            stamp_ns INTEGER NOT NULL,
            received_ns INTEGER NOT NULL,
            object_id,                        -- no type: keeps an int an int and a str a str
            detector_label TEXT,
            box TEXT NOT NULL,                -- JSON [x0, y0, x1, y1]
            task TEXT,
            bundle_id TEXT,
            bundle_version INTEGER,
            bundle_kind TEXT,
            encoder TEXT
        )""",
        "CREATE INDEX crops_robot ON crops(robot, id)",
        # The robot's per-affordance view, one row per name: ranking by |prob - 0.5| in SQL.
        """CREATE TABLE crop_scores (
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            idx INTEGER NOT NULL,
            name TEXT NOT NULL,
            prob REAL NOT NULL,
            uncertain INTEGER NOT NULL,
            PRIMARY KEY (crop_id, idx)
        )""",
        "CREATE INDEX crop_scores_name ON crop_scores(name, crop_id)",
        """CREATE TABLE proposals (
            id INTEGER PRIMARY KEY,
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            oracle TEXT NOT NULL,
            affordances TEXT NOT NULL,        -- JSON {name: 0 | 1}
            raw TEXT,
            template TEXT,
            latency_s REAL NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            attempts INTEGER NOT NULL DEFAULT 1,
            created_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX proposals_crop ON proposals(crop_id, oracle)",
        """CREATE TABLE labels (
            id INTEGER PRIMARY KEY,
            crop_id INTEGER NOT NULL REFERENCES crops(id) ON DELETE CASCADE,
            affordance TEXT NOT NULL,
            value INTEGER NOT NULL CHECK (value IN (0, 1)),
            raw_value INTEGER,
            confidence TEXT NOT NULL,
            oracle TEXT NOT NULL,
            evidence TEXT NOT NULL DEFAULT '',
            details TEXT NOT NULL DEFAULT '{}',
            raw TEXT,
            template TEXT,
            latency_s REAL NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            attempts INTEGER NOT NULL DEFAULT 1,
            who TEXT,
            created_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX labels_crop ON labels(crop_id, affordance, id)",
        "CREATE INDEX labels_affordance ON labels(affordance, crop_id)",
        """CREATE TABLE vocabulary (
            name TEXT PRIMARY KEY,
            antonym TEXT,
            status TEXT NOT NULL CHECK (status IN ('proposed', 'accepted', 'rejected', 'base')),
            provenance TEXT NOT NULL DEFAULT '{}',
            created_ns INTEGER NOT NULL,
            updated_ns INTEGER NOT NULL
        )""",
        """CREATE TABLE bundles (
            bundle_id TEXT PRIMARY KEY,
            lineage TEXT NOT NULL,
            version INTEGER NOT NULL,
            parent_version INTEGER,
            status TEXT NOT NULL CHECK (status IN ('candidate', 'accepted', 'rejected')),
            learner TEXT,
            affordances TEXT NOT NULL,        -- JSON list
            figures TEXT NOT NULL DEFAULT '{}',
            packed BLOB,
            created_ns INTEGER NOT NULL,
            updated_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX bundles_lineage ON bundles(lineage, status, version)",
        """CREATE TABLE acks (
            id INTEGER PRIMARY KEY,
            robot TEXT NOT NULL,
            bundle_id TEXT,
            version INTEGER,
            kind TEXT,
            accepted INTEGER NOT NULL,
            reason TEXT,
            detail TEXT NOT NULL DEFAULT '',
            active_id TEXT,
            active_version INTEGER,
            active_kind TEXT,
            stamp_ns INTEGER NOT NULL,
            received_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX acks_robot ON acks(robot, id)",
    ],
    # 2: oracle spending per hour (for budgets) and persistent counters; usage already in
    # labels and proposals is carried over so a budget sees it.
    [
        """CREATE TABLE oracle_usage (
            oracle TEXT NOT NULL,
            hour INTEGER NOT NULL,            -- unix time // 3600
            calls INTEGER NOT NULL DEFAULT 0,
            tokens_in INTEGER NOT NULL DEFAULT 0,
            tokens_out INTEGER NOT NULL DEFAULT 0,
            cost REAL NOT NULL DEFAULT 0,
            PRIMARY KEY (oracle, hour)
        )""",
        f"""INSERT INTO oracle_usage (oracle, hour, calls, tokens_in, tokens_out, cost)
            SELECT oracle, hour, sum(calls), sum(tokens_in), sum(tokens_out), sum(cost) FROM (
                SELECT oracle, created_ns / {_HOUR_NS} AS hour, attempts AS calls, tokens_in, tokens_out, cost
                FROM labels
                UNION ALL
                SELECT oracle, created_ns / {_HOUR_NS}, attempts, tokens_in, tokens_out, cost FROM proposals
            ) GROUP BY oracle, hour""",
        "CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL)",
    ],
    # 2: why the robot forwarded the crop ("uncertain", "requested", "audit"). Audited crops
    # are a random sample of confident ones: the unbiased evidence for refits and drift.
    [
        "ALTER TABLE crops ADD COLUMN reason TEXT",
        "CREATE INDEX crops_reason ON crops(reason, id)",
    ],
]
SCHEMA_VERSION = len(MIGRATIONS)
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


# ---------------------------------------------------------------- the store

_CROP_COLS = ("id, sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, object_id, "
              "detector_label, box, task, bundle_id, bundle_version, bundle_kind, encoder, reason")
_LABEL_COLS = ("id, crop_id, affordance, value, raw_value, confidence, oracle, evidence, details, raw, template, "
               "latency_s, tokens_in, tokens_out, cost, attempts, who, created_ns")
# The newest label of each (crop, affordance): later answers correct earlier ones.
_LATEST_LABELS = ("SELECT l.* FROM labels l WHERE l.id = "
                  "(SELECT max(l2.id) FROM labels l2 WHERE l2.crop_id = l.crop_id AND l2.affordance = l.affordance)")


class DiscoveryStore:
    """The peer's SQLite file. Thread-safe (one connection behind a lock); a context manager.

    ``max_crops`` bounds the crops kept: after each insert the oldest unlabelled crops go
    first, labelled ones only when no unlabelled crop is left (the crop just added is never
    the one evicted). ``create=False`` refuses a path that does not exist yet.
    """

    def __init__(self, path: str | os.PathLike, *, max_crops: int | None = None, create: bool = True,
                 busy_timeout_s: float = 30.0):
        self.path = Path(path)
        if max_crops is not None and (isinstance(max_crops, bool) or not isinstance(max_crops, int) or max_crops < 1):
            raise UserInputError(f"max_crops must be a positive integer or None, got {max_crops!r}")
        self.max_crops = max_crops
        self.busy_timeout_s = float(busy_timeout_s)
        self.evicted = 0  # crops evicted by this object (the file keeps the total)
        if not self.path.exists():
            if not create:
                raise UserInputError(f"{self.path}: no such discovery store")
            self.path.parent.mkdir(parents=True, exist_ok=True)
        elif self.path.is_dir():
            raise UserInputError(f"{self.path}: is a directory, not a discovery store file")
        self._lock = threading.RLock()
        self._conn = self._connect()
        try:
            self._migrate()
        except BaseException:
            self._conn.close()
            raise

    # ------------------------------------------------------------ connection and migrations

    def _connect(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(str(self.path), timeout=self.busy_timeout_s, isolation_level=None,
                                   check_same_thread=False)
        except sqlite3.Error as e:
            raise UserInputError(f"{self.path}: cannot open the store ({e})") from None
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise UserInputError(f"{self.path}: the store needs WAL mode, the file system gave {mode!r}")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as e:
            conn.close()
            raise UserInputError(f"{self.path}: not a discovery store ({e})") from None
        except BaseException:
            conn.close()
            raise
        return conn

    def _migrate(self) -> None:
        c = self._conn
        with self._lock:
            version = int(c.execute("PRAGMA user_version").fetchone()[0])
            if version > SCHEMA_VERSION:
                raise UserInputError(f"{self.path}: store schema version {version} is newer than this code knows "
                                     f"({SCHEMA_VERSION}); upgrade a4d-edge to open it")
            if version == SCHEMA_VERSION:
                return
            with self._write() as c:
                version = int(c.execute("PRAGMA user_version").fetchone()[0])  # another process may have won
                if version == 0:
                    app = int(c.execute("PRAGMA application_id").fetchone()[0])
                    tables = c.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()[0]
                    if tables or app not in (0, APPLICATION_ID):
                        raise UserInputError(f"{self.path}: an SQLite file that is not a discovery store")
                for i in range(version, SCHEMA_VERSION):
                    for stmt in MIGRATIONS[i]:
                        c.execute(stmt)
                    c.execute(f"PRAGMA user_version = {i + 1}")
                    log.info("%s: migrated store schema to version %d", self.path, i + 1)

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: committed (durably) when the block ends, rolled back on error."""
        with self._lock:
            c = self._conn
            c.execute("BEGIN IMMEDIATE")
            try:
                yield c
                c.execute("COMMIT")
            except BaseException:
                if c.in_transaction:
                    c.execute("ROLLBACK")
                raise

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """A read transaction: several SELECTs see one snapshot even if another process writes."""
        with self._lock:
            c = self._conn
            c.execute("BEGIN")
            try:
                yield c
            finally:
                if c.in_transaction:
                    c.execute("COMMIT")

    @property
    def schema_version(self) -> int:
        with self._lock:
            return int(self._conn.execute("PRAGMA user_version").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> DiscoveryStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ crops

    def add_crop(self, jpeg: bytes, meta: dict, embedding: np.ndarray, received_ns: int) -> tuple[int, bool]:
        """Store one uncertain crop (``meta``: the validated ``a4d.uncertain/v1`` attachment).

        Returns ``(crop_id, is_new)``; a JPEG already stored (same sha256) returns the
        existing id and ``False`` without writing. Returns only after COMMIT. Raises
        :class:`InputRejected` (``bad_crop``) for content that cannot be stored.
        """
        jpeg = bytes(jpeg)
        if not jpeg.startswith(_JPEG_MAGIC):
            raise InputRejected("bad_crop", "crop bytes are not a JPEG")
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.ndim != 1 or emb.shape[0] == 0 or not np.all(np.isfinite(emb)):
            raise InputRejected("bad_crop", f"embedding must be a finite 1-D vector, got shape {emb.shape}")
        row, scores = _crop_row(meta)
        digest = sha256(jpeg).hexdigest()
        with self._write() as c:
            hit = c.execute("SELECT id FROM crops WHERE sha256 = ?", (digest,)).fetchone()
            if hit is not None:
                return int(hit[0]), False
            cur = c.execute(
                "INSERT INTO crops (sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, "
                "object_id, detector_label, box, task, bundle_id, bundle_version, bundle_kind, encoder, reason) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (digest, jpeg, emb.astype("<f4").tobytes(), int(emb.shape[0]), row["robot"], row["camera"],
                 row["seq"], row["stamp_ns"], int(received_ns), row["object_id"], row["detector_label"],
                 row["box"], row["task"], row["bundle_id"], row["bundle_version"], row["bundle_kind"],
                 row["encoder"], row["reason"]),
            )
            crop_id = int(cur.lastrowid or 0)
            c.executemany("INSERT INTO crop_scores (crop_id, idx, name, prob, uncertain) VALUES (?, ?, ?, ?, ?)",
                          [(crop_id, i, n, p, u) for i, (n, p, u) in enumerate(scores)])
            if self.max_crops is not None:
                self._evict(c, self.max_crops, keep=crop_id)
        return crop_id, True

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
        first_new: int | None = None
        with self._write() as c:
            for i, values, scores in rows:
                hit = c.execute("SELECT id FROM crops WHERE sha256 = ?", (values[0],)).fetchone()
                if hit is not None:
                    out[i] = (int(hit[0]), False)
                    continue
                cur = c.execute(
                    "INSERT INTO crops (sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, "
                    "object_id, detector_label, box, task, bundle_id, bundle_version, bundle_kind, encoder, reason) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", values)
                crop_id = int(cur.lastrowid or 0)
                first_new = crop_id if first_new is None else first_new
                c.executemany("INSERT INTO crop_scores (crop_id, idx, name, prob, uncertain) VALUES (?, ?, ?, ?, ?)",
                              [(crop_id, k, n, p, u) for k, (n, p, u) in enumerate(scores)])
                out[i] = (crop_id, True)
            if self.max_crops is not None and first_new is not None:
                self._evict_older(c, self.max_crops, first_new)
        return out

    def _crop_insert(self, jpeg: bytes, meta: dict, embedding: np.ndarray, received_ns: int
                     ) -> tuple[tuple, list[tuple[str, float, int]]]:
        """The crops row's values (sha256 first) and its scores; :class:`InputRejected` (``bad_crop``)."""
        if not jpeg.startswith(_JPEG_MAGIC):
            raise InputRejected("bad_crop", "crop bytes are not a JPEG")
        emb = np.asarray(embedding, dtype=np.float32)
        if emb.ndim != 1 or emb.shape[0] == 0 or not np.all(np.isfinite(emb)):
            raise InputRejected("bad_crop", f"embedding must be a finite 1-D vector, got shape {emb.shape}")
        row, scores = _crop_row(meta)
        values = (sha256(jpeg).hexdigest(), jpeg, emb.astype("<f4").tobytes(), int(emb.shape[0]), row["robot"],
                  row["camera"], row["seq"], row["stamp_ns"], int(received_ns), row["object_id"],
                  row["detector_label"], row["box"], row["task"], row["bundle_id"], row["bundle_version"],
                  row["bundle_kind"], row["encoder"], row["reason"])
        return values, scores

    def _evict_older(self, c: sqlite3.Connection, max_crops: int, first_kept: int) -> None:
        """Retention for a group: as :meth:`_evict`, among crops older than the group's first."""
        self._evict_where(c, max_crops, "id < ?", first_kept)

    def _evict(self, c: sqlite3.Connection, max_crops: int, keep: int) -> None:
        self._evict_where(c, max_crops, "id != ?", keep)

    def _evict_where(self, c: sqlite3.Connection, max_crops: int, spare: str, arg: int) -> None:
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
        _bump(c, "evicted_crops", len(ids))
        self.evicted += len(ids)
        log.debug("evicted %d crops (max_crops=%d)", len(ids), max_crops)

    def crop(self, crop_id: int) -> StoredCrop:
        """One crop with its JPEG and embedding; :class:`UnknownCrop` if absent."""
        with self._read() as c:
            got = _load_crops(c, [int(crop_id)])
        if not got:
            raise UnknownCrop(int(crop_id))
        return got[0]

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
            with self._read() as c:
                got = _load_crops(c, [crop_id])
            if got:
                yield got[0]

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
            return _load_crops(c, ids)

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

    # ------------------------------------------------------------ proposals and labels

    def add_proposal(self, crop_id: int, proposal: Proposal, *, created_ns: int | None = None) -> int:
        """Record an oracle's affordance proposal for a crop (one transaction, with its usage)."""
        now = time.time_ns() if created_ns is None else int(created_ns)
        affs = {str(k): int(v) for k, v in proposal.affordances.items()}
        u = proposal.usage
        with self._write() as c:
            _require_crop(c, crop_id)
            cur = c.execute(
                "INSERT INTO proposals (crop_id, oracle, affordances, raw, template, latency_s, tokens_in, "
                "tokens_out, cost, attempts, created_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(crop_id), proposal.oracle, json.dumps(affs, sort_keys=True), proposal.raw, proposal.template,
                 float(u.latency_s), int(u.tokens_in), int(u.tokens_out), float(u.cost), int(u.attempts), now))
            _add_usage(c, proposal.oracle, u, now)
            return int(cur.lastrowid or 0)

    def proposals(self, crop_id: int | None = None, oracle: str | None = None) -> list[StoredProposal]:
        where: list[str] = []
        args: list[Any] = []
        if crop_id is not None:
            where.append("crop_id = ?")
            args.append(int(crop_id))
        if oracle is not None:
            where.append("oracle = ?")
            args.append(oracle)
        sql = ("SELECT id, crop_id, oracle, affordances, raw, template, latency_s, tokens_in, tokens_out, cost, "
               "attempts, created_ns FROM proposals" + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY id")
        with self._lock:
            rows = self._conn.execute(sql, args).fetchall()
        return [StoredProposal(id=r[0], crop_id=r[1], oracle=r[2], affordances=json.loads(r[3]), raw=r[4],
                               template=r[5], usage=Usage(latency_s=r[6], tokens_in=r[7], tokens_out=r[8],
                                                          cost=r[9], attempts=r[10]), created_ns=r[11])
                for r in rows]

    def add_label(self, crop_id: int, label: Label, who: str | None = None, *, created_ns: int | None = None) -> int:
        """Record one (crop, affordance) label (one transaction, with its usage); returns its id.

        Labels are never overwritten: a later label for the same (crop, affordance) wins
        in :meth:`labelled_examples`, the earlier one stays as history.
        """
        try:
            check_name(label.affordance)
        except ValueError as e:
            raise UserInputError(str(e)) from None
        if label.value not in (0, 1) or label.confidence not in CONFIDENCES:
            raise UserInputError(f"malformed label {label!r}")
        now = time.time_ns() if created_ns is None else int(created_ns)
        u = label.usage
        with self._write() as c:
            _require_crop(c, crop_id)
            cur = c.execute(
                "INSERT INTO labels (crop_id, affordance, value, raw_value, confidence, oracle, evidence, details, "
                "raw, template, latency_s, tokens_in, tokens_out, cost, attempts, who, created_ns) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(crop_id), label.affordance, int(label.value),
                 None if label.raw_value is None else int(label.raw_value), label.confidence, label.oracle,
                 label.evidence or "", json.dumps(label.details or {}, sort_keys=True, default=str), label.raw,
                 label.template, float(u.latency_s), int(u.tokens_in), int(u.tokens_out), float(u.cost),
                 int(u.attempts), who, now))
            _add_usage(c, label.oracle, u, now)
            return int(cur.lastrowid or 0)

    def delete_label(self, label_id: int, *, oracle: str | None = None) -> StoredLabel | None:
        """Withdraw one label (a person's undo of a mis-keyed answer) in one transaction.

        Only the row of ``label_id`` goes (and only if its oracle is ``oracle``, when
        given); earlier labels of the same (crop, affordance) count again. Returns the
        deleted label, or None when there is no such label (of that oracle).
        """
        with self._write() as c:
            r = c.execute(f"SELECT {_LABEL_COLS} FROM labels WHERE id = ?", (int(label_id),)).fetchone()
            if r is None or (oracle is not None and r[6] != oracle):
                return None
            c.execute("DELETE FROM labels WHERE id = ?", (int(label_id),))
        return _label_from_row(r)

    def labels(self, affordance: str | None = None, crop_id: int | None = None) -> list[StoredLabel]:
        """Every label row (history included), oldest first."""
        where: list[str] = []
        args: list[Any] = []
        if affordance is not None:
            where.append("affordance = ?")
            args.append(affordance)
        if crop_id is not None:
            where.append("crop_id = ?")
            args.append(int(crop_id))
        sql = f"SELECT {_LABEL_COLS} FROM labels" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        with self._lock:
            return [_label_from_row(r) for r in self._conn.execute(sql, args)]

    def labelled_examples(self, affordance: str, *, encoder: str | None = None, audit: bool | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """What a learner trains on: ``(crop_ids [N] int64, embeddings [N, D] float32, values [N] int64,
        object_ids [N] str)`` — the latest label of each crop for ``affordance``, by crop id.

        ``encoder`` keeps only crops embedded by that encoder fingerprint; embeddings of
        different lengths (two encoders) without it are a :class:`UserInputError`.
        ``audit``: True keeps only audited crops (forwarded at random while the robot was
        sure), False leaves them out, None keeps every crop.
        """
        sql = (f"SELECT c.id, c.embedding, c.dim, c.object_id, l.value FROM ({_LATEST_LABELS} AND l.affordance = ?) l "
               "JOIN crops c ON c.id = l.crop_id")
        args: list[Any] = [affordance]
        where = []
        if encoder is not None:
            where.append("c.encoder = ?")
            args.append(encoder)
        if audit is not None:
            where.append("c.reason = ?" if audit else "(c.reason IS NULL OR c.reason != ?)")
            args.append(AUDIT)
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY c.id"
        with self._lock:
            rows = self._conn.execute(sql, args).fetchall()
        dims = {r[2] for r in rows}
        if len(dims) > 1:
            raise UserInputError(f"labelled crops for {affordance!r} have embeddings of sizes {sorted(dims)} "
                                 "(several encoders); pass encoder= to pick one")
        ids = np.array([r[0] for r in rows], dtype=np.int64)
        dim = dims.pop() if dims else 0
        emb = np.stack([np.frombuffer(r[1], dtype="<f4") for r in rows]).astype(np.float32) if rows \
            else np.zeros((0, dim), np.float32)
        values = np.array([r[4] for r in rows], dtype=np.int64)
        objs = [f"crop{r[0]}" if r[3] is None or r[3] == "" else str(r[3]) for r in rows]
        return ids, emb, values, objs

    def recent_sources(self, limit: int = 8) -> list[tuple[str, str]]:
        """The (robot, camera) pairs of the newest crops, newest first, at most ``limit``."""
        with self._lock:
            rows = self._conn.execute("SELECT robot, camera, max(id) AS last FROM crops GROUP BY robot, camera "
                                      "ORDER BY last DESC LIMIT ?", (int(limit),)).fetchall()
        return [(str(r[0]), str(r[1])) for r in rows]

    def audited(self, affordance: str) -> list[tuple[float, int, str, int | None]]:
        """Audited crops labelled for ``affordance``: ``(robot's η, label, object id, bundle version)``.

        What the robots decided on a random sample of crops they were sure about, against
        the oracle: the drift monitor's evidence (crops whose bundle had no such axis are left out).
        """
        sql = (f"SELECT s.prob, l.value, c.object_id, c.id, c.bundle_version FROM ({_LATEST_LABELS} "
               "AND l.affordance = ?) l JOIN crops c ON c.id = l.crop_id "
               "JOIN crop_scores s ON s.crop_id = c.id AND s.name = ? WHERE c.reason = ? ORDER BY c.id")
        with self._lock:
            rows = self._conn.execute(sql, (affordance, affordance, AUDIT)).fetchall()
        return [(float(r[0]), int(r[1]), f"crop{r[3]}" if r[2] is None or r[2] == "" else str(r[2]),
                 None if r[4] is None else int(r[4])) for r in rows]

    def label_counts(self) -> dict[str, dict[int, int]]:
        """``{affordance: {0: n, 1: n}}`` over the latest label of each (crop, affordance)."""
        out: dict[str, dict[int, int]] = {}
        with self._lock:
            for aff, value, n in self._conn.execute(
                    f"SELECT affordance, value, count(*) FROM ({_LATEST_LABELS}) GROUP BY affordance, value"):
                out.setdefault(aff, {0: 0, 1: 0})[int(value)] = int(n)
        return out

    def labels_by_oracle(self) -> dict[str, dict[str, int]]:
        """``{oracle: {affordance: number of labels}}`` over every label row (history included)."""
        out: dict[str, dict[str, int]] = {}
        with self._lock:
            for oracle, aff, n in self._conn.execute(
                    "SELECT oracle, affordance, count(*) FROM labels GROUP BY oracle, affordance ORDER BY oracle"):
                out.setdefault(oracle, {})[aff] = int(n)
        return out

    # ------------------------------------------------------------ oracle usage (budgets)

    def record_usage(self, oracle: str, usage: Usage, *, at_ns: int | None = None) -> None:
        """Count an oracle call that stored nothing (unusable reply, skipped) against its budget."""
        with self._write() as c:
            _add_usage(c, oracle, usage, time.time_ns() if at_ns is None else int(at_ns))

    def oracle_usage(self, oracle: str | None = None, *, since_ns: int | None = None) -> dict[str, dict[str, float]]:
        """``{oracle: {calls, tokens_in, tokens_out, cost}}`` from hour buckets.

        ``since_ns`` counts whole hours: the bucket containing it and every later one.
        """
        where: list[str] = []
        args: list[Any] = []
        if oracle is not None:
            where.append("oracle = ?")
            args.append(oracle)
        if since_ns is not None:
            where.append("hour >= ?")
            args.append(int(since_ns) // _HOUR_NS)
        sql = ("SELECT oracle, sum(calls), sum(tokens_in), sum(tokens_out), sum(cost) FROM oracle_usage"
               + (" WHERE " + " AND ".join(where) if where else "") + " GROUP BY oracle ORDER BY oracle")
        with self._lock:
            return {r[0]: {"calls": int(r[1]), "tokens_in": int(r[2]), "tokens_out": int(r[3]), "cost": float(r[4])}
                    for r in self._conn.execute(sql, args)}

    # ------------------------------------------------------------ vocabulary

    def vocab_upsert(self, name: str, antonym: str | None = None, status: str | None = None,
                     provenance: dict | None = None) -> VocabEntry:
        """Insert or update a vocabulary entry.

        ``None`` keeps what is stored (a new entry defaults to ``proposed``);
        ``provenance`` keys are merged into the stored provenance.
        """
        name = _check_vocab_name(name)
        if status is not None and status not in VOCAB_STATUSES:
            raise UserInputError(f"vocabulary status must be one of {VOCAB_STATUSES}, got {status!r}")
        now = time.time_ns()
        with self._write() as c:
            old = c.execute("SELECT antonym, status, provenance, created_ns FROM vocabulary WHERE name = ?",
                            (name,)).fetchone()
            if old is None:
                prov = dict(provenance or {})
                c.execute("INSERT INTO vocabulary (name, antonym, status, provenance, created_ns, updated_ns) "
                          "VALUES (?, ?, ?, ?, ?, ?)",
                          (name, antonym, status or "proposed", json.dumps(prov, sort_keys=True), now, now))
                return VocabEntry(name, antonym, status or "proposed", prov, now, now)
            prov = {**json.loads(old[2]), **(provenance or {})}
            entry = VocabEntry(name, antonym if antonym is not None else old[0], status or old[1], prov, old[3], now)
            c.execute("UPDATE vocabulary SET antonym = ?, status = ?, provenance = ?, updated_ns = ? WHERE name = ?",
                      (entry.antonym, entry.status, json.dumps(prov, sort_keys=True), now, name))
            return entry

    def vocab_propose(self, name: str, antonym: str | None, proposed_by: str, *, crop_id: int | None = None,
                      at_ns: int | None = None) -> VocabEntry:
        """Note that an oracle proposed ``name`` for a crop: new names enter as ``proposed``.

        The provenance keeps ``proposed_by`` (oracles), ``first_seen_ns``, ``first_crop``,
        ``n_crops`` (proposals naming it) and ``merged_into``; an existing entry's status
        is left alone. Atomic, so concurrent proposals are all counted.
        """
        name = _check_vocab_name(name)
        now = time.time_ns() if at_ns is None else int(at_ns)
        with self._write() as c:
            old = c.execute("SELECT antonym, status, provenance, created_ns FROM vocabulary WHERE name = ?",
                            (name,)).fetchone()
            if old is None:
                prov = {"proposed_by": [proposed_by], "first_seen_ns": now, "first_crop": crop_id, "n_crops": 1,
                        "merged_into": None}
                c.execute("INSERT INTO vocabulary (name, antonym, status, provenance, created_ns, updated_ns) "
                          "VALUES (?, ?, 'proposed', ?, ?, ?)", (name, antonym, json.dumps(prov, sort_keys=True),
                                                                 now, now))
                return VocabEntry(name, antonym, "proposed", prov, now, now)
            prov = json.loads(old[2])
            by = list(prov.get("proposed_by") or [])
            if proposed_by not in by:
                by.append(proposed_by)
            prov.update(proposed_by=by, n_crops=int(prov.get("n_crops") or 0) + 1)
            prov.setdefault("first_seen_ns", now)
            prov.setdefault("first_crop", crop_id)
            prov.setdefault("merged_into", None)
            ant = old[0] if old[0] is not None else antonym
            c.execute("UPDATE vocabulary SET antonym = ?, provenance = ?, updated_ns = ? WHERE name = ?",
                      (ant, json.dumps(prov, sort_keys=True), now, name))
            return VocabEntry(name, ant, old[1], prov, old[3], now)

    def vocab(self, status: str | Sequence[str] | None = None) -> list[VocabEntry]:
        """Vocabulary entries by name, optionally only those with ``status`` (one or several)."""
        sql = "SELECT name, antonym, status, provenance, created_ns, updated_ns FROM vocabulary"
        args: list[Any] = []
        if status is not None:
            wanted = [status] if isinstance(status, str) else list(status)
            sql += f" WHERE status IN ({', '.join('?' * len(wanted))})"
            args += wanted
        with self._lock:
            rows = self._conn.execute(sql + " ORDER BY name", args).fetchall()
        return [VocabEntry(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5]) for r in rows]

    def vocab_entry(self, name: str) -> VocabEntry | None:
        with self._lock:
            r = self._conn.execute("SELECT name, antonym, status, provenance, created_ns, updated_ns "
                                   "FROM vocabulary WHERE name = ?", (name,)).fetchone()
        return None if r is None else VocabEntry(r[0], r[1], r[2], json.loads(r[3]), r[4], r[5])

    def set_vocab_status(self, name: str, status: str, *, merged_into: str | None = None) -> VocabEntry:
        """Accept, reject (``merged_into``: the synonym it was folded into) or re-propose a name."""
        if status not in VOCAB_STATUSES:
            raise UserInputError(f"vocabulary status must be one of {VOCAB_STATUSES}, got {status!r}")
        if self.vocab_entry(name) is None:
            raise UserInputError(f"no vocabulary entry {name!r}")
        return self.vocab_upsert(name, status=status,
                                 provenance={"merged_into": merged_into} if merged_into is not None else None)

    # ------------------------------------------------------------ bundles

    def add_bundle(self, bundle_id: str, lineage: str, version: int, affordances: Sequence[str], *,
                   parent_version: int | None = None, status: str = "candidate", learner: str | None = None,
                   figures: dict | None = None, packed: bytes | None = None,
                   created_ns: int | None = None) -> StoredBundle:
        """Record a built bundle (normally a ``candidate`` until the gate decides)."""
        if status not in BUNDLE_STATUSES:
            raise UserInputError(f"bundle status must be one of {BUNDLE_STATUSES}, got {status!r}")
        now = time.time_ns() if created_ns is None else int(created_ns)
        b = StoredBundle(str(bundle_id), str(lineage), int(version), parent_version, status, learner,
                         list(affordances), dict(figures or {}), None if packed is None else bytes(packed), now, now)
        try:
            with self._write() as c:
                c.execute("INSERT INTO bundles (bundle_id, lineage, version, parent_version, status, learner, "
                          "affordances, figures, packed, created_ns, updated_ns) "
                          "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                          (b.bundle_id, b.lineage, b.version, b.parent_version, b.status, b.learner,
                           json.dumps(b.affordances), json.dumps(b.figures, sort_keys=True, default=float),
                           b.packed, now, now))
        except sqlite3.IntegrityError:
            raise UserInputError(f"bundle {bundle_id!r} is already in the store") from None
        return b

    def set_bundle_status(self, bundle_id: str, status: str, figures: dict | None = None) -> StoredBundle:
        """The gate's verdict; ``figures`` (gate metrics) are merged into the stored ones."""
        if status not in BUNDLE_STATUSES:
            raise UserInputError(f"bundle status must be one of {BUNDLE_STATUSES}, got {status!r}")
        with self._write() as c:
            r = c.execute("SELECT figures FROM bundles WHERE bundle_id = ?", (bundle_id,)).fetchone()
            if r is None:
                raise UserInputError(f"no bundle {bundle_id!r} in the store")
            merged = {**json.loads(r[0]), **(figures or {})}
            c.execute("UPDATE bundles SET status = ?, figures = ?, updated_ns = ? WHERE bundle_id = ?",
                      (status, json.dumps(merged, sort_keys=True, default=float), time.time_ns(), bundle_id))
        got = self.bundle(bundle_id)
        if got is None:  # deleted by another process in between
            raise UserInputError(f"no bundle {bundle_id!r} in the store")
        return got

    def bundle(self, bundle_id: str) -> StoredBundle | None:
        """One bundle with its packed bytes."""
        got = self._bundles("WHERE bundle_id = ?", [bundle_id], with_packed=True)
        return got[0] if got else None

    def bundle_meta(self, bundle_id: str) -> StoredBundle | None:
        """One bundle without its packed bytes (a cheap lookup)."""
        got = self._bundles("WHERE bundle_id = ?", [bundle_id], with_packed=False)
        return got[0] if got else None

    def bundles(self, status: str | None = None, *, lineage: str | None = None,
                with_packed: bool = False) -> list[StoredBundle]:
        """Bundles by lineage and version; packed bytes only with ``with_packed``."""
        where: list[str] = []
        args: list[Any] = []
        if status is not None:
            where.append("status = ?")
            args.append(status)
        if lineage is not None:
            where.append("lineage = ?")
            args.append(lineage)
        return self._bundles(("WHERE " + " AND ".join(where)) if where else "", args, with_packed)

    def latest_accepted(self, lineage: str) -> StoredBundle | None:
        """The newest accepted bundle of ``lineage`` (with bytes): what the peer serves."""
        got = self._bundles("WHERE lineage = ? AND status = 'accepted'", [lineage], with_packed=True,
                            order="version DESC, created_ns DESC, rowid DESC LIMIT 1")
        return got[0] if got else None

    def next_version(self, lineage: str) -> int:
        """One more than any version of ``lineage`` ever built (candidates included), at least 1."""
        with self._lock:
            r = self._conn.execute("SELECT max(version) FROM bundles WHERE lineage = ?", (lineage,)).fetchone()
        return int(r[0] or 0) + 1

    def _bundles(self, where: str, args: list, with_packed: bool,
                 order: str = "lineage, version, created_ns") -> list[StoredBundle]:
        packed = "packed" if with_packed else "NULL"
        with self._lock:
            rows = self._conn.execute(
                f"SELECT bundle_id, lineage, version, parent_version, status, learner, affordances, figures, {packed}, "
                f"created_ns, updated_ns FROM bundles {where} ORDER BY {order}", args).fetchall()
        return [StoredBundle(r[0], r[1], r[2], r[3], r[4], r[5], json.loads(r[6]), json.loads(r[7]),
                             None if r[8] is None else bytes(r[8]), r[9], r[10]) for r in rows]

    # ------------------------------------------------------------ acks and the fleet

    def add_ack(self, ack: dict, *, received_ns: int | None = None) -> int:
        """Record a robot's ``a4d.ack/v1`` message; :class:`InputRejected` (``bad_ack``) if malformed."""
        try:
            S.validate(S.ACK, ack)
        except S.SchemaError as e:
            raise InputRejected("bad_ack", str(e)) from None
        now = time.time_ns() if received_ns is None else int(received_ns)
        active = ack["active"]
        with self._write() as c:
            cur = c.execute(
                "INSERT INTO acks (robot, bundle_id, version, kind, accepted, reason, detail, active_id, "
                "active_version, active_kind, stamp_ns, received_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (ack["robot"], ack["bundle_id"], ack["version"], ack["kind"], int(bool(ack["accepted"])),
                 ack["reason"], ack["detail"], active["id"], active["version"], active["kind"], ack["stamp_ns"], now))
            return int(cur.lastrowid or 0)

    def fleet(self) -> dict[str, dict]:
        """Per robot: the bundle it runs (from its latest ack), that ack, and ack counts."""
        out: dict[str, dict] = {}
        with self._read() as c:
            counts = {r[0]: (int(r[1]), int(r[2])) for r in c.execute(
                "SELECT robot, count(*), sum(accepted = 0) FROM acks GROUP BY robot")}
            for r in c.execute(
                    "SELECT robot, bundle_id, version, kind, accepted, reason, detail, active_id, active_version, "
                    "active_kind, stamp_ns, received_ns FROM acks a WHERE id = "
                    "(SELECT max(id) FROM acks b WHERE b.robot = a.robot) ORDER BY robot"):
                n, rejected = counts.get(r[0], (0, 0))
                out[r[0]] = {
                    "bundle_id": r[7], "version": r[8], "kind": r[9],
                    "last_ack": {"bundle_id": r[1], "version": r[2], "kind": r[3], "accepted": bool(r[4]),
                                 "reason": r[5], "detail": r[6], "stamp_ns": r[10], "received_ns": r[11]},
                    "acks": n, "rejected": rejected,
                }
        return out

    # ------------------------------------------------------------ summary

    def counts(self) -> dict:
        """A JSON-able summary for the peer's status queryable (string keys throughout)."""
        with self._read() as c:
            crops = int(c.execute("SELECT count(*) FROM crops").fetchone()[0])
            labelled = int(c.execute("SELECT count(DISTINCT crop_id) FROM labels").fetchone()[0])
            n_labels = int(c.execute("SELECT count(*) FROM labels").fetchone()[0])
            n_props = int(c.execute("SELECT count(*) FROM proposals").fetchone()[0])
            evicted = _counter(c, "evicted_crops")
            by_status: dict[str, int] = {s: 0 for s in BUNDLE_STATUSES}
            for s, n in c.execute("SELECT status, count(*) FROM bundles GROUP BY status"):
                by_status[s] = int(n)
            robots = {r[0]: int(r[1]) for r in c.execute("SELECT robot, count(*) FROM crops GROUP BY robot")}
        vocab: dict[str, list[str]] = {s: [] for s in VOCAB_STATUSES}
        for e in self.vocab():
            vocab[e.status].append(e.name)
        return {
            "schema_version": SCHEMA_VERSION,
            "crops": crops,
            "crops_by_robot": robots,
            "labelled_crops": labelled,
            "evicted_crops": evicted,
            "labels": n_labels,
            "proposals": n_props,
            "labels_by_affordance": {a: {str(v): n for v, n in d.items()} for a, d in self.label_counts().items()},
            "labels_by_oracle": self.labels_by_oracle(),
            "oracle_usage": self.oracle_usage(),
            "vocabulary": vocab,
            "bundles": by_status,
            "fleet": self.fleet(),
        }

    # ------------------------------------------------------------ export

    def export_dataset(self, out_dir: str | os.PathLike, affordances: Iterable[str] | None = None,
                       calib_fraction: float = 0.25, seed: int = 0, *, synthetic: bool = False) -> Path:
        """Write the labelled crops as an ``a4d.dataset/v1`` folder that ``load_dataset`` reads.

        One ``labels.jsonl`` line per (crop, affordance) with the latest label; images are the
        stored JPEGs (``images/crop<id>.jpg``); ``object_id`` is the robot's object id or
        ``crop<id>``; splits ``train``/``calib`` are disjoint by object, chosen by ``seed``.
        The folder appears whole (written aside, then renamed); an existing non-empty
        ``out_dir`` is refused.
        """
        from ..dataset import Record, append_records, write_meta
        from ..fsutil import atomic_write_bytes

        out = Path(out_dir)
        if not (0.0 <= float(calib_fraction) < 1.0):
            raise UserInputError(f"calib_fraction must lie in [0, 1), got {calib_fraction!r}")
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UserInputError(f"{out}: exists and is not an empty folder; export needs a new one")
        wanted = None if affordances is None else sorted(set(affordances))
        # A second connection: one snapshot for the whole export without blocking this store's writers.
        conn = sqlite3.connect(str(self.path), timeout=self.busy_timeout_s, isolation_level=None)
        try:
            conn.execute("BEGIN")
            sql = (f"SELECT l.crop_id, l.affordance, l.value FROM ({_LATEST_LABELS}) l"
                   + (f" WHERE l.affordance IN ({', '.join('?' * len(wanted))})" if wanted else "")
                   + " ORDER BY l.crop_id, l.affordance")
            labels = conn.execute(sql, wanted or []).fetchall()
            if wanted:
                missing = sorted(set(wanted) - {r[1] for r in labels})
                if missing:
                    raise UserInputError(f"no labels for affordance(s) {missing} in {self.path}")
            if not labels:
                raise UserInputError(f"{self.path}: no labelled crops to export")
            crop_ids = sorted({r[0] for r in labels})
            info = {}
            for cid in crop_ids:
                r = conn.execute("SELECT object_id, detector_label FROM crops WHERE id = ?", (cid,)).fetchone()
                obj = f"crop{cid}" if r[0] is None or r[0] == "" else str(r[0])
                info[cid] = (obj, r[1] or "unknown")
            antonyms = {r[0]: r[1] for r in conn.execute("SELECT name, antonym FROM vocabulary") if r[1]}
            objects = sorted({o for o, _ in info.values()})
            rng = random.Random(seed)
            rng.shuffle(objects)
            n_calib = round(float(calib_fraction) * len(objects))
            if calib_fraction > 0 and len(objects) >= 2:
                n_calib = min(max(n_calib, 1), len(objects) - 1)
            elif len(objects) < 2:
                n_calib = 0
            calib = set(objects[:n_calib])
            tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
            if tmp.exists():
                shutil.rmtree(tmp)
            (tmp / "images").mkdir(parents=True)
            try:
                for cid in crop_ids:
                    jpeg = conn.execute("SELECT jpeg FROM crops WHERE id = ?", (cid,)).fetchone()[0]
                    atomic_write_bytes(tmp / "images" / f"crop{cid}.jpg", bytes(jpeg))
                records = [Record(image=f"images/crop{cid}.jpg", affordance=aff, label=int(v),
                                  object_class=info[cid][1], split="calib" if info[cid][0] in calib else "train",
                                  object_id=info[cid][0]) for cid, aff, v in labels]
                affs = sorted({r.affordance for r in records})
                append_records(tmp, records)
                write_meta(tmp, {
                    "affordances": affs, "synthetic": bool(synthetic), "source": "a4d-edge discovery store",
                    "store": str(self.path), "exported_ns": time.time_ns(), "seed": int(seed),
                    "calib_fraction": float(calib_fraction),
                    "antonyms": {a: antonyms[a] for a in affs if a in antonyms},
                    "counts": {"images": len(crop_ids), "labels": len(records), "objects": len(objects),
                               "calib_objects": len(calib)},
                })
                if out.exists():
                    out.rmdir()
                os.replace(tmp, out)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            conn.close()
        log.info("exported %d labels on %d crops to %s", len(records), len(crop_ids), out)
        return out


# ---------------------------------------------------------------- helpers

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
        raise InputRejected("bad_crop", f"uncertain metadata: {type(e).__name__}: {e}") from None
    if not (len(names) == len(probs) == len(unc)) or len(box) != 4:
        raise InputRejected("bad_crop", "names, probs and uncertain differ in length, or box is not 4 numbers")
    if row["object_id"] is not None and not isinstance(row["object_id"], (int, str)):
        raise InputRejected("bad_crop", f"object_id must be an int, a string or null, got {row['object_id']!r}")
    return row, list(zip(names, probs, unc, strict=True))


def _load_crops(c: sqlite3.Connection, ids: list[int]) -> list[StoredCrop]:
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


def _label_from_row(r: Sequence) -> StoredLabel:
    return StoredLabel(id=r[0], crop_id=r[1], affordance=r[2], value=int(r[3]), raw_value=r[4], confidence=r[5],
                       oracle=r[6], evidence=r[7], details=json.loads(r[8]), raw=r[9], template=r[10],
                       usage=Usage(latency_s=r[11], tokens_in=r[12], tokens_out=r[13], cost=r[14], attempts=r[15]),
                       who=r[16], created_ns=r[17])


def _require_crop(c: sqlite3.Connection, crop_id: int) -> None:
    if c.execute("SELECT 1 FROM crops WHERE id = ?", (int(crop_id),)).fetchone() is None:
        raise UnknownCrop(int(crop_id))


def _add_usage(c: sqlite3.Connection, oracle: str, u: Usage, at_ns: int) -> None:
    c.execute("INSERT INTO oracle_usage (oracle, hour, calls, tokens_in, tokens_out, cost) VALUES (?, ?, ?, ?, ?, ?) "
              "ON CONFLICT (oracle, hour) DO UPDATE SET calls = calls + excluded.calls, "
              "tokens_in = tokens_in + excluded.tokens_in, tokens_out = tokens_out + excluded.tokens_out, "
              "cost = cost + excluded.cost",
              (oracle, at_ns // _HOUR_NS, int(u.attempts), int(u.tokens_in), int(u.tokens_out), float(u.cost)))


def _bump(c: sqlite3.Connection, name: str, n: int) -> None:
    c.execute("INSERT INTO counters (name, value) VALUES (?, ?) "
              "ON CONFLICT (name) DO UPDATE SET value = value + excluded.value", (name, int(n)))


def _counter(c: sqlite3.Connection, name: str) -> int:
    r = c.execute("SELECT value FROM counters WHERE name = ?", (name,)).fetchone()
    return 0 if r is None else int(r[0])


def _check_vocab_name(name: str) -> str:
    try:
        return check_name(name)
    except ValueError as e:
        raise UserInputError(str(e)) from None
