"""Acks and the fleet: what each robot said about each push, the newest ``keep_acks`` per robot."""

from __future__ import annotations

import time

from ... import schema as S
from ...errors import InputKind, InputRejected
from .base import StoreBase, replayed


class FleetMixin(StoreBase):
    @replayed
    def add_ack(self, ack: dict, *, received_ns: int | None = None) -> int:
        """Record a robot's ``a4d.ack/v1`` message; :class:`InputRejected` (``bad_ack``) if malformed.

        The same ack (robot, bundle, version and the robot's stamp) is stored once, however many
        peers sharing the store received it; then only the robot's newest ``keep_acks`` acks stay
        (all of them when ``keep_acks`` is None).
        """
        try:
            S.validate(S.ACK, ack)
        except S.SchemaError as e:
            raise InputRejected(InputKind.BAD_ACK, str(e)) from None
        now = time.time_ns() if received_ns is None else int(received_ns)
        active = ack["active"]
        with self._write() as c:
            self._db.serialize(c, "acks")
            hit = c.execute("SELECT id FROM acks WHERE robot = ? AND stamp_ns = ? AND bundle_id IS NOT DISTINCT FROM ? "
                            "AND version IS NOT DISTINCT FROM ? AND accepted = ?",
                            (ack["robot"], ack["stamp_ns"], ack["bundle_id"], ack["version"],
                             int(bool(ack["accepted"])))).fetchone()
            if hit is not None:
                return int(hit[0])
            ack_id = self._db.insert(
                c, "INSERT INTO acks (robot, bundle_id, version, kind, accepted, reason, detail, active_id, "
                "active_version, active_kind, stamp_ns, received_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (ack["robot"], ack["bundle_id"], ack["version"], ack["kind"], int(bool(ack["accepted"])),
                 ack["reason"], ack["detail"], active["id"], active["version"], active["kind"], ack["stamp_ns"], now))
            if self.keep_acks is not None:
                c.execute("DELETE FROM acks WHERE robot = ? AND id < (SELECT min(id) FROM (SELECT id FROM acks "
                          "WHERE robot = ? ORDER BY id DESC LIMIT ?) newest)",
                          (ack["robot"], ack["robot"], int(self.keep_acks)))
            return ack_id

    @replayed
    def fleet(self) -> dict[str, dict]:
        """Per robot: the bundle it runs (from its latest ack), that ack, and ack counts (of the acks kept)."""
        out: dict[str, dict] = {}
        with self._read() as c:
            counts = {r[0]: (int(r[1]), int(r[2])) for r in c.execute(
                "SELECT robot, count(*), sum(CASE WHEN accepted = 0 THEN 1 ELSE 0 END) FROM acks GROUP BY robot")}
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
