"""Proposals, labels and oracle spending; the leases that let peers sharing a store label each crop once."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ...errors import UserInputError
from ...vocabulary import check_name
from ..oracles.base import CONFIDENCES, Label, Proposal, Usage
from .base import StoreBase, replayed
from .crops import require_crop
from .migrations import _HOUR_NS
from .rows import AUDIT, StoredLabel, StoredProposal

_LABEL_COLS = ("id, crop_id, affordance, value, raw_value, confidence, oracle, evidence, details, raw, template, "
               "latency_s, tokens_in, tokens_out, cost, attempts, who, created_ns")
# The newest label of each (crop, affordance): later answers correct earlier ones.
_LATEST_LABELS = ("SELECT l.* FROM labels l WHERE l.id = "
                  "(SELECT max(l2.id) FROM labels l2 WHERE l2.crop_id = l.crop_id AND l2.affordance = l.affordance)")


class LabelsMixin(StoreBase):
    @replayed
    def add_proposal(self, crop_id: int, proposal: Proposal, *, created_ns: int | None = None) -> int:
        """Record an oracle's affordance proposal for a crop (one transaction, with its usage)."""
        now = time.time_ns() if created_ns is None else int(created_ns)
        affs = {str(k): int(v) for k, v in proposal.affordances.items()}
        u = proposal.usage
        with self._write() as c:
            require_crop(c, crop_id)
            pid = self._db.insert(
                c, "INSERT INTO proposals (crop_id, oracle, affordances, raw, template, latency_s, tokens_in, "
                "tokens_out, cost, attempts, created_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(crop_id), proposal.oracle, json.dumps(affs, sort_keys=True), proposal.raw, proposal.template,
                 float(u.latency_s), int(u.tokens_in), int(u.tokens_out), float(u.cost), int(u.attempts), now))
            add_usage(c, proposal.oracle, u, now)
            return pid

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

    @replayed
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
            require_crop(c, crop_id)
            lid = self._db.insert(
                c, "INSERT INTO labels (crop_id, affordance, value, raw_value, confidence, oracle, evidence, details, "
                "raw, template, latency_s, tokens_in, tokens_out, cost, attempts, who, created_ns) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (int(crop_id), label.affordance, int(label.value),
                 None if label.raw_value is None else int(label.raw_value), label.confidence, label.oracle,
                 label.evidence or "", json.dumps(label.details or {}, sort_keys=True, default=str), label.raw,
                 label.template, float(u.latency_s), int(u.tokens_in), int(u.tokens_out), float(u.cost),
                 int(u.attempts), who, now))
            add_usage(c, label.oracle, u, now)
            return lid

    @replayed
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
        return label_from_row(r)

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
            return [label_from_row(r) for r in self._conn.execute(sql, args)]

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
                    f"SELECT affordance, value, count(*) FROM ({_LATEST_LABELS}) latest GROUP BY affordance, value"):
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

    @replayed
    def record_usage(self, oracle: str, usage: Usage, *, at_ns: int | None = None) -> None:
        """Count an oracle call that stored nothing (unusable reply, skipped) against its budget."""
        with self._write() as c:
            add_usage(c, oracle, usage, time.time_ns() if at_ns is None else int(at_ns))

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

    # ------------------------------------------------------------ the label queue across peers

    @replayed
    def claim_crop(self, crop_id: int, owner: str, lease_s: float, *, now_ns: int | None = None) -> bool:
        """Take the lease on labelling ``crop_id`` for ``lease_s``: False while another owner's lease runs.

        Peers sharing one store each claim a crop before asking the oracles about it, so each crop
        is labelled by one peer; a lease of a peer that died ends by itself. The owner's own lease
        is renewed. False too for a crop that is gone (evicted).
        """
        now = time.time_ns() if now_ns is None else int(now_ns)
        with self._write() as c:
            if c.execute("SELECT 1 FROM crops WHERE id = ?", (int(crop_id),)).fetchone() is None:
                return False
            cur = c.execute(
                "INSERT INTO label_claims (crop_id, owner, until_ns) VALUES (?, ?, ?) "
                "ON CONFLICT (crop_id) DO UPDATE SET owner = excluded.owner, until_ns = excluded.until_ns "
                "WHERE label_claims.until_ns < ? OR label_claims.owner = excluded.owner",
                (int(crop_id), owner, now + int(lease_s * 1e9), now))
            return int(cur.rowcount) == 1

    @replayed
    def release_crop(self, crop_id: int, owner: str) -> None:
        """End ``owner``'s lease on ``crop_id`` (its labelling ran to an end, or waits for the oracle)."""
        with self._write() as c:
            c.execute("DELETE FROM label_claims WHERE crop_id = ? AND owner = ?", (int(crop_id), owner))

    def claims(self) -> dict[int, tuple[str, int]]:
        """``{crop_id: (owner, lease end ns)}`` of every lease held now or expired unreleased."""
        with self._lock:
            return {int(r[0]): (str(r[1]), int(r[2]))
                    for r in self._conn.execute("SELECT crop_id, owner, until_ns FROM label_claims")}


def label_from_row(r: Sequence) -> StoredLabel:
    return StoredLabel(id=r[0], crop_id=r[1], affordance=r[2], value=int(r[3]), raw_value=r[4], confidence=r[5],
                       oracle=r[6], evidence=r[7], details=json.loads(r[8]), raw=r[9], template=r[10],
                       usage=Usage(latency_s=r[11], tokens_in=r[12], tokens_out=r[13], cost=r[14], attempts=r[15]),
                       who=r[16], created_ns=r[17])


def add_usage(c: Any, oracle: str, u: Usage, at_ns: int) -> None:
    c.execute("INSERT INTO oracle_usage (oracle, hour, calls, tokens_in, tokens_out, cost) VALUES (?, ?, ?, ?, ?, ?) "
              "ON CONFLICT (oracle, hour) DO UPDATE SET calls = oracle_usage.calls + excluded.calls, "
              "tokens_in = oracle_usage.tokens_in + excluded.tokens_in, "
              "tokens_out = oracle_usage.tokens_out + excluded.tokens_out, cost = oracle_usage.cost + excluded.cost",
              (oracle, at_ns // _HOUR_NS, int(u.attempts), int(u.tokens_in), int(u.tokens_out), float(u.cost)))
