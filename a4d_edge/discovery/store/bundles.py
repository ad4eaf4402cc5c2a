"""Bundles: every candidate the gate looked at, accepted ones with their signed bytes."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

from ...errors import UserInputError
from .base import StoreBase, replayed
from .rows import BUNDLE_STATUSES, StoredBundle


class BundlesMixin(StoreBase):
    @replayed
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
        except self._db.integrity_errors:
            raise UserInputError(f"bundle {bundle_id!r} is already in the store") from None
        return b

    @replayed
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
                            order=f"version DESC, created_ns DESC, {self._db.tiebreak} LIMIT 1")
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

    def latest_accepted_version(self, lineage: str) -> int | None:
        """The newest accepted version of ``lineage`` (a cheap look: peers sharing a store follow each other)."""
        with self._lock:
            r = self._conn.execute("SELECT max(version) FROM bundles WHERE lineage = ? AND status = 'accepted'",
                                   (lineage,)).fetchone()
        return None if r is None or r[0] is None else int(r[0])
