"""The vocabulary: proposed, accepted, rejected and base affordance names with their provenance."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

from ...errors import UserInputError
from ...vocabulary import check_name
from .base import StoreBase, replayed
from .rows import VOCAB_STATUSES, VocabEntry


class VocabMixin(StoreBase):
    @replayed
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
            self._db.serialize(c, "vocabulary")  # peers sharing the store: one upsert at a time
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

    @replayed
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
            self._db.serialize(c, "vocabulary")  # peers sharing the store: one upsert at a time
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


def _check_vocab_name(name: str) -> str:
    try:
        return check_name(name)
    except ValueError as e:
        raise UserInputError(str(e)) from None
