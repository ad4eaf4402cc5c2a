"""Forward uncertain crops to discovery without ever slowing inference.

The camera worker only does O(window) arithmetic here (token bucket, cosine against a
short window of recent embeddings) and a non-blocking put into a bounded queue; JPEG
encoding and the Zenoh put happen on this module's own thread. Every drop is counted by
cause: ``rate_limited``, ``duplicate``, ``queue_full``, ``encode_failed``, ``publish_failed``.
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from a4d_edge import schema

from .status import Stats
from .workers import stop_worker

Clock = Callable[[], float]
# publish(camera, jpeg bytes, attachment bytes)
PublishFn = Callable[[str, bytes, bytes], None]

log = logging.getLogger("a4d_edge.runtime.forward")


class TokenBucket:
    def __init__(self, rate: float, burst: int, clock: Clock = time.monotonic):
        self.rate = float(rate)
        self.burst = float(max(burst, 0))
        self.tokens = self.burst
        self.clock = clock
        self.t = clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class Dedup:
    """Is this embedding within ``threshold`` cosine of one seen in the last ``window_s``?"""

    def __init__(self, window_s: float, threshold: float, max_items: int = 256, clock: Clock = time.monotonic):
        self.window_s = window_s
        self.threshold = threshold
        self.clock = clock
        self._items: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=max_items)

    def seen(self, emb: np.ndarray) -> bool:
        now = self.clock()
        while self._items and now - self._items[0][0] > self.window_s:
            self._items.popleft()
        e = np.asarray(emb, np.float32).ravel()
        n = float(np.linalg.norm(e))
        if not np.isfinite(n) or n == 0:
            return False
        e = e / n
        if self._items:
            recent = np.stack([x for _, x in self._items])
            if float(np.max(recent @ e)) >= self.threshold:
                return True
        self._items.append((now, e))
        return False


@dataclass
class UncertainItem:
    crop_rgb: np.ndarray  # the crop at source resolution (a copy: frames are reused)
    meta: dict[str, Any]  # the JSON attachment, already complete


class UncertainForwarder:
    def __init__(self, publish: PublishFn, stats: Stats, *, rate: float, burst: int, dedup_window_s: float,
                 dedup_threshold: float, dedup_max: int = 256, queue_size: int = 16, jpeg_quality: int = 90):
        self._publish = publish
        self.stats = stats
        self.bucket = TokenBucket(rate, burst)
        self.dedup = Dedup(dedup_window_s, dedup_threshold, dedup_max)
        self._q: queue.Queue[UncertainItem | None] = queue.Queue(maxsize=max(1, queue_size))
        self._lock = threading.Lock()
        self.jpeg_quality = jpeg_quality
        self._thread = threading.Thread(target=self._drain, name="a4d-uncertain", daemon=True)
        self._stop = threading.Event()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        stop_worker(self._stop, self._q, self._thread, 2.0)

    def offer(self, crop_rgb: np.ndarray, embedding: np.ndarray, meta: dict[str, Any], requested: bool = False) -> bool:
        """Called from a camera worker: cheap, never blocks; True if queued.

        ``requested`` crops (a planner asked for the whole frame) skip dedup and the token
        bucket: the request itself is rate-limited and bounded in crops by the node.
        """
        with self._lock:
            if not requested and self.dedup.seen(embedding):
                self.stats.uncertain(False, "duplicate")
                return False
            if not requested and not self.bucket.take():
                self.stats.uncertain(False, "rate_limited")
                return False
        try:
            self._q.put_nowait(UncertainItem(np.ascontiguousarray(crop_rgb).copy(), meta))
            return True
        except queue.Full:
            self.stats.uncertain(False, "queue_full")
            return False

    def _drain(self) -> None:
        while not self._stop.is_set():
            item = self._q.get()
            if item is None:
                break
            try:
                ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(item.crop_rgb, cv2.COLOR_RGB2BGR),
                                        [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                if not ok:
                    raise ValueError("cv2.imencode returned False")
            except Exception as e:  # noqa: BLE001 - a crop we cannot encode is dropped, counted
                self.stats.uncertain(False, "encode_failed")
                self.stats.log_once("uncertain_encode_failed", "could not encode an uncertain crop: %s", e)
                continue
            try:
                schema.validate(schema.UNCERTAIN, item.meta)
                self._publish(item.meta["camera"], jpeg.tobytes(), json.dumps(item.meta).encode())
                self.stats.uncertain(True)
            except Exception as e:  # noqa: BLE001 - the session may be closing
                self.stats.uncertain(False, "publish_failed")
                self.stats.log_once("uncertain_publish_failed", "could not publish an uncertain crop: %s", e)
