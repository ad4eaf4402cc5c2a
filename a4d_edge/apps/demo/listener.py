"""What the demo hears: its Zenoh subscriptions, and the worker that writes the annotated frames.

Zenoh runs the callbacks on its own threads, and a slow callback holds up every message behind
it. So a callback only parses, counts under the lock and, for a frame worth saving, hands the
JPEG and its message to a bounded queue; one worker thread decodes, annotates and writes the
PNGs. A frame the full queue cannot take is not saved (the next one will be).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from a4d_edge import contract

log = logging.getLogger(__name__)

FRAMES_KEPT = 30  # camera JPEGs kept by seq, for the affordance message that names one
SAVE_QUEUE = 4  # frames waiting for the PNG writer
THIRD_LEARNED = 3  # the third frame served with the new affordance is always saved (if there is room)


@dataclass
class StoryLog:
    """What the demo saw, in order; also the summary's source. Every field is read and written under ``lock``."""

    lines: list[str] = field(default_factory=list)
    acks: list[dict] = field(default_factory=list)
    resolutions: int = 0
    uncertain_seen: int = 0
    versions: list[int] = field(default_factory=list)
    messages: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)


def query_json(session: Any, key: str, timeout: float = 2.0) -> dict | None:
    """The first JSON reply to a Zenoh query on ``key``; None when nothing answered (a missed status is retried)."""
    from a4d_edge.procs import query_status

    try:
        return query_status(session, key, timeout, required=False)
    except Exception:  # noqa: BLE001 - a missed status is retried
        return None


class DemoListener:
    """Subscribes to the robot's camera, affordance, ack, uncertain and resolution keys.

    ``on_ack`` receives each runtime ack (on a Zenoh thread: it must only hand the ack on).
    ``saved`` lists the PNGs written, once :meth:`close` has drained the writer.
    """

    def __init__(self, robot: str, camera: str, affordance: str, out: Path, frames_to_save: int,
                 save_every_s: float, story: StoryLog, on_ack: Any):
        self.robot, self.camera, self.affordance, self.out = robot, camera, affordance, Path(out)
        self.frames_to_save, self.save_every_s = frames_to_save, save_every_s
        self.story, self.on_ack = story, on_ack
        self._lock = threading.Lock()  # guards every field below
        self._frames: dict[int, bytes] = {}
        self._reserved = 0  # frames handed to the writer (written or waiting)
        self._last_save = 0.0
        self._learned_frames = 0
        self._saved: list[str] = []
        self._work: queue.Queue[tuple[bytes, dict] | None] = queue.Queue(maxsize=SAVE_QUEUE)
        self._writer = threading.Thread(target=self._write_frames, name="demo-frames", daemon=True)
        self._writer.start()
        self._subs: list[Any] = []

    def subscribe(self, session: Any) -> None:
        r, c = self.robot, self.camera
        self._subs = [session.declare_subscriber(contract.image_key(r, c), self._on_image),
                      session.declare_subscriber(contract.affordance_key(r, c), self._on_affordance),
                      session.declare_subscriber(contract.ack_key(r), self._on_ack),
                      session.declare_subscriber(contract.uncertain_key(r, c), self._on_uncertain),
                      session.declare_subscriber(contract.resolution_key(r, c), self._on_resolution)]

    @property
    def saved(self) -> list[str]:
        with self._lock:
            return list(self._saved)

    def close(self, timeout: float = 30.0) -> None:
        """Stop listening, then let the writer finish the frames it was handed (at most ``timeout`` s)."""
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - a session already closed took its subscribers with it
                log.debug("undeclare", exc_info=True)
        self._subs = []
        try:
            self._work.put(None, timeout=timeout)
        except queue.Full:
            log.warning("the frame writer did not drain its queue in %.0f s", timeout)
            return
        self._writer.join(timeout=timeout)

    # ------------------------------------------------------------ Zenoh callbacks (no file I/O here)

    def _on_image(self, sample: Any) -> None:
        try:
            meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
            seq = int(meta.get("seq", -1))
        except Exception:  # noqa: BLE001 - a frame we cannot index is simply not saved
            return
        jpeg = sample.payload.to_bytes()
        with self._lock:
            self._frames[seq] = jpeg
            for k in sorted(self._frames)[:-FRAMES_KEPT]:
                self._frames.pop(k, None)

    def _on_affordance(self, sample: Any) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            v = int(msg["bundle"]["version"])
        except (ValueError, KeyError, TypeError):
            return
        with self.story.lock:
            self.story.messages += 1
            if v not in self.story.versions:
                self.story.versions.append(v)
        now = time.monotonic()
        with self._lock:
            jpeg = self._frames.get(msg.get("seq"))
            learned = self.affordance in msg.get("names", ())
            if learned:
                self._learned_frames += 1
            want = (self._reserved < self.frames_to_save and bool(msg.get("crops"))
                    and (now - self._last_save > self.save_every_s
                         or (learned and self._learned_frames == THIRD_LEARNED)))
            if jpeg is None or not want:
                return
            try:
                self._work.put_nowait((jpeg, msg))
            except queue.Full:
                return
            self._reserved += 1
            self._last_save = now

    def _on_ack(self, sample: Any) -> None:
        try:
            ack = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        self.on_ack(ack)

    def _on_uncertain(self, sample: Any) -> None:
        with self.story.lock:
            self.story.uncertain_seen += 1

    def _on_resolution(self, sample: Any) -> None:
        with self.story.lock:
            self.story.resolutions += 1

    # ------------------------------------------------------------ the writer thread

    def _write_frames(self) -> None:
        import cv2

        from a4d_edge.preprocess import decode_image

        from .annotate import annotate

        while (item := self._work.get()) is not None:
            jpeg, msg = item
            path = self.out / f"frame_{msg['seq']:05d}_v{msg['bundle']['version']}.png"
            try:
                cv2.imwrite(str(path), annotate(decode_image(jpeg), msg, highlight=self.affordance))
            except Exception:  # noqa: BLE001 - a frame that cannot be drawn is not saved; the story goes on
                log.warning("annotated frame %s not written", path, exc_info=True)
                continue
            with self._lock:
                self._saved.append(str(path))
