"""The peer's crop intake: Zenoh callback → fair bounded queue → validator pool → group commit.

- **The callback** only checks the sizes it is told (a crop or attachment over its limit is
  ``rejected_too_large`` without being copied out of Zenoh) and copies the sample into a
  :class:`FairQueue`, bounded in items (``intake.queue``), in bytes (``intake.queue_bytes``) and
  per robot (``intake.robot_queue``). When it is full, the robot holding the most queued crops
  loses its oldest one, unless that is the sender itself, whose new crop is dropped instead:
  one robot's flood costs that robot, not the others (every drop is ``intake_queue_full``).
- **Validator threads** (``intake.workers``) take crops robot by robot in turn and check them
  (:meth:`DiscoveryPeer.validate_crop`: the key, the attachment's schema, encoder and embedding,
  the JPEG's header and a bounded decode whose pixels are dropped at once). What goes on is the
  JPEG bytes, the attachment without its embedding, and the embedding as float32.
- **One writer thread** commits what was validated in groups: a transaction per
  ``intake.commit_max`` crops or ``intake.commit_ms`` after the first crop of the group, whichever
  comes first, so one fsync carries many crops. ``stored`` and ``duplicate`` are counted, and
  the crops handed to the labeller, only after that transaction has committed.

Lean: the standard library and numpy only.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from a4d_edge.errors import InputRejected

if TYPE_CHECKING:
    from .config import IntakeCfg
    from .store import DiscoveryStore

log = logging.getLogger("a4d_edge.discovery.intake")


@dataclass
class Pending:
    """An uncertain sample as copied out of Zenoh."""

    robot: str  # the key's robot segment, only for fairness (validation reads the key again)
    key: str
    payload: bytes
    attachment: bytes | None
    received_ns: int

    @property
    def size(self) -> int:
        return len(self.payload) + (len(self.attachment) if self.attachment is not None else 0)


@dataclass
class ValidCrop:
    """A crop that passed every check: what the store needs, no decoded pixels."""

    jpeg: bytes
    meta: dict  # the a4d.uncertain/v1 attachment without its embedding
    embedding: np.ndarray  # float32 [dim]
    received_ns: int

    @property
    def size(self) -> int:
        return len(self.jpeg) + int(self.embedding.nbytes) + 2048  # the attachment's fields, roughly


class FairQueue:
    """Per-robot FIFOs served in turn, bounded in items, bytes and items per robot.

    :meth:`put` never blocks: it returns how many crops were dropped to make room (the new
    one, or the oldest of the robot holding the most). :meth:`get` takes the next robot's
    oldest crop, so a robot with 200 crops queued and one with 1 are served alternately.
    """

    def __init__(self, max_items: int, max_bytes: int, per_robot: int):
        self.max_items, self.max_bytes, self.per_robot = int(max_items), int(max_bytes), int(per_robot)
        self._q: collections.OrderedDict[str, collections.deque[Pending]] = collections.OrderedDict()
        self._items = 0
        self._bytes = 0
        self._cond = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        with self._cond:
            return self._items

    @property
    def nbytes(self) -> int:
        with self._cond:
            return self._bytes

    def put(self, item: Pending) -> tuple[bool, int]:
        """(kept, crops dropped): the new crop is kept unless its own robot is the one to lose."""
        size = item.size
        with self._cond:
            if self._closed or size > self.max_bytes:
                return False, 1
            own = self._q.get(item.robot)
            if own is not None and len(own) >= self.per_robot:
                return False, 1
            dropped = 0
            while self._items + 1 > self.max_items or self._bytes + size > self.max_bytes:
                victim = max(self._q, key=lambda r: len(self._q[r]))
                mine = len(own) if own is not None else 0
                if victim == item.robot or len(self._q[victim]) <= mine + 1:
                    return False, dropped + 1  # the sender holds (about) the most: its new crop goes
                old = self._q[victim].popleft()
                self._items -= 1
                self._bytes -= old.size
                if not self._q[victim]:
                    del self._q[victim]
                dropped += 1
            if own is None:
                own = self._q[item.robot] = collections.deque()
            own.append(item)
            self._items += 1
            self._bytes += size
            self._cond.notify()
            return True, dropped

    def get(self, timeout: float) -> Pending | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._q:
                left = deadline - time.monotonic()
                if self._closed or left <= 0:
                    return None
                self._cond.wait(left)
            robot, q = next(iter(self._q.items()))
            item = q.popleft()
            if q:
                self._q.move_to_end(robot)  # the next robot's turn
            else:
                del self._q[robot]
            self._items -= 1
            self._bytes -= item.size
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _Ready:
    """Validated crops waiting for the writer: bounded in items and bytes; a full buffer makes validators wait."""

    def __init__(self, max_items: int, max_bytes: int):
        self.max_items, self.max_bytes = max_items, max_bytes
        self._q: collections.deque[ValidCrop] = collections.deque()
        self._bytes = 0
        self._cond = threading.Condition()

    def put(self, item: ValidCrop, stop: threading.Event) -> bool:
        with self._cond:
            while self._q and (len(self._q) >= self.max_items or self._bytes + item.size > self.max_bytes):
                if stop.is_set():
                    return False
                self._cond.wait(0.2)
            self._q.append(item)
            self._bytes += item.size
            self._cond.notify_all()
            return True

    def take(self, n: int, timeout: float) -> list[ValidCrop]:
        """Up to ``n`` crops; waits at most ``timeout`` for the first."""
        with self._cond:
            if not self._q and timeout > 0:
                self._cond.wait(timeout)
            out: list[ValidCrop] = []
            while self._q and len(out) < n:
                item = self._q.popleft()
                self._bytes -= item.size
                out.append(item)
            if out:
                self._cond.notify_all()
            return out


class CropIntake:
    """The pipeline for one peer. ``validate(pending)`` raises :class:`InputRejected` or returns a
    :class:`ValidCrop`; ``on_stored(crop_id)`` runs for each new crop after its transaction committed."""

    def __init__(self, cfg: IntakeCfg, store: DiscoveryStore, validate: Callable[[Pending], ValidCrop],
                 count: Callable[..., None], on_stored: Callable[[int], None], stop: threading.Event):
        self.cfg, self.store, self.validate, self.count, self.on_stored = cfg, store, validate, count, on_stored
        self.stop = stop
        self.queue = FairQueue(cfg.queue, cfg.queue_bytes, cfg.robot_queue)
        self.ready = _Ready(max(2 * cfg.commit_max, cfg.workers), max(cfg.queue_bytes // 4, cfg.max_payload_bytes))

    def loops(self) -> list[tuple[str, Callable[[], None]]]:
        return [*((f"intake-{i}", self._validate_loop) for i in range(self.cfg.workers)),
                ("intake-writer", self._write_loop)]

    def offer(self, sample: Any) -> None:
        """From the Zenoh callback: size checks, one copy, a non-blocking put (never raises)."""
        try:
            lim = self.cfg
            att = sample.attachment
            if len(sample.payload) > lim.max_payload_bytes or (att is not None
                                                                and len(att) > lim.max_attachment_bytes):
                self.count("rejected_too_large")  # not even copied out of Zenoh
                return
            key = str(sample.key_expr)
            parts = key.split("/")
            item = Pending(parts[1] if len(parts) > 1 else "", key, sample.payload.to_bytes(),
                           None if att is None else att.to_bytes(), time.time_ns())
            kept, dropped = self.queue.put(item)
            if kept:
                self.count("uncertain_received")
            if dropped:
                self.count("intake_queue_full", dropped)
                if kept:
                    self.count("intake_fair_drops", dropped)  # another robot's oldest made room
        except Exception:  # noqa: BLE001 - never let a callback raise
            self.count("callback_failed")

    def close(self) -> None:
        self.queue.close()

    def _validate_loop(self) -> None:
        while not self.stop.is_set():
            item = self.queue.get(timeout=0.5)
            if item is None:
                continue
            try:
                crop = self.validate(item)
            except InputRejected as e:
                self.count(f"rejected_{e.kind}")
                log.debug("skipped an uncertain message: %s", e)
                continue
            except Exception:  # noqa: BLE001 - one message never stops the peer
                self.count("intake_failed")
                log.exception("intake of an uncertain message failed")
                continue
            del item  # the raw attachment (with its embedding as JSON text) is not kept
            if not self.ready.put(crop, self.stop):
                break

    def _write_loop(self) -> None:
        linger = self.cfg.commit_ms / 1000.0
        while True:
            stopping = self.stop.is_set()
            batch = self.ready.take(self.cfg.commit_max, 0.0 if stopping else 0.5)
            if not batch:
                if stopping:
                    return
                continue
            t_first = time.monotonic()
            while len(batch) < self.cfg.commit_max and not self.stop.is_set():
                left = t_first + linger - time.monotonic()
                if left <= 0:
                    break
                batch += self.ready.take(self.cfg.commit_max - len(batch), left)
            self._commit(batch)

    def _commit(self, batch: list[ValidCrop]) -> None:
        try:
            results = self.store.add_crops([(c.jpeg, c.meta, c.embedding, c.received_ns) for c in batch])
        except Exception:  # noqa: BLE001 - the group is lost to an error the log names; the peer goes on
            self.count("intake_failed", len(batch))
            log.exception("committing %d crops failed", len(batch))
            return
        self.count("intake_commits")
        for r in results:  # the transaction has committed: now they count as stored
            if isinstance(r, InputRejected):
                self.count(f"rejected_{r.kind}")
                continue
            crop_id, new = r
            self.count("stored" if new else "duplicate")
            if new:
                self.on_stored(crop_id)


__all__ = ["CropIntake", "FairQueue", "Pending", "ValidCrop"]
