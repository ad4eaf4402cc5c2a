"""Counters, rates and latency percentiles behind the status queryable.

Every problem is counted by kind and logged once per kind (with its reason), so a camera
that sends garbage at 30 Hz fills a counter, not the log.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import numpy as np

log = logging.getLogger("a4d_edge.runtime")


class OnceLogger:
    """Log the first occurrence of each kind at WARNING, later ones at DEBUG."""

    def __init__(self, logger: logging.Logger = log):
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        self._log = logger

    def __call__(self, kind: str, msg: str, *args: object) -> None:
        with self._lock:
            first = kind not in self._seen
            self._seen.add(kind)
        if first:
            self._log.warning("[%s] " + msg + " (further %s events are counted in status, not logged)",
                              kind, *args, kind)
        else:
            self._log.debug("[%s] " + msg, kind, *args)


class RateMeter:
    """Events per second over a sliding window."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._t: collections.deque[float] = collections.deque(maxlen=4096)

    def tick(self, now: float | None = None) -> None:
        self._t.append(time.monotonic() if now is None else now)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        t = [x for x in list(self._t) if now - x <= self.window_s]
        if len(t) < 2:
            return 0.0
        span = max(now - t[0], 1e-3)
        return len(t) / span


class CameraStats:
    def __init__(self) -> None:
        self.frames_in = 0
        self.frames_out = 0
        self.stale_skipped = 0
        self.errors = 0
        self.last_seq: int | None = None
        self.rate_in = RateMeter()
        self.rate_out = RateMeter()

    def to_dict(self) -> dict[str, Any]:
        return {"in_hz": round(self.rate_in.rate(), 3), "out_hz": round(self.rate_out.rate(), 3),
                "frames_in": self.frames_in, "frames_out": self.frames_out,
                "stale_skipped": self.stale_skipped, "errors": self.errors}


class Stats:
    """Thread-safe counters for the whole process."""

    def __init__(self, latency_window: int = 2048):
        self._lock = threading.Lock()
        self.started = time.monotonic()
        self.cameras: dict[str, CameraStats] = collections.defaultdict(CameraStats)
        self.errors: collections.Counter[str] = collections.Counter()
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=latency_window)
        self.swaps_accepted = 0
        self.swaps_rejected: collections.Counter[str] = collections.Counter()
        self.uncertain_sent = 0
        self.uncertain_dropped: collections.Counter[str] = collections.Counter()
        self.requests_received = 0
        self.requests_served = 0
        self.requests_refused: collections.Counter[str] = collections.Counter()
        self.log_once = OnceLogger()

    def error(self, kind: str, detail: str, camera: str | None = None) -> None:
        with self._lock:
            self.errors[kind] += 1
            if camera is not None:
                self.cameras[camera].errors += 1
        self.log_once(kind, "%s%s", f"camera {camera}: " if camera else "", detail)

    def frame_in(self, camera: str, seq: int | None) -> None:
        """Count a frame taken up; a seq gap means frames replaced unseen (newest-only)."""
        with self._lock:
            cs = self.cameras[camera]
            cs.frames_in += 1
            cs.rate_in.tick()
            if seq is not None:
                if cs.last_seq is not None and seq > cs.last_seq + 1:
                    cs.stale_skipped += seq - cs.last_seq - 1
                cs.last_seq = seq

    def frame_out(self, camera: str, total_ms: float) -> None:
        with self._lock:
            cs = self.cameras[camera]
            cs.frames_out += 1
            cs.rate_out.tick()
            self.latency_ms.append(total_ms)

    def swap(self, accepted: bool, reason: str | None = None) -> None:
        with self._lock:
            if accepted:
                self.swaps_accepted += 1
            else:
                self.swaps_rejected[reason or "unknown"] += 1

    def uncertain(self, sent: bool, cause: str | None = None) -> None:
        with self._lock:
            if sent:
                self.uncertain_sent += 1
            else:
                self.uncertain_dropped[cause or "unknown"] += 1

    def latency(self) -> dict[str, Any]:
        with self._lock:
            lat = np.asarray(self.latency_ms, dtype=np.float64)
        if lat.size == 0:
            return {"p50": None, "p99": None, "n": 0}
        return {"p50": round(float(np.percentile(lat, 50)), 3), "p99": round(float(np.percentile(lat, 99)), 3),
                "n": int(lat.size)}

    def snapshot(self) -> dict[str, Any]:
        lat = self.latency()
        with self._lock:
            return {
                "uptime_s": round(time.monotonic() - self.started, 3),
                "cameras": {name: cs.to_dict() for name, cs in self.cameras.items()},
                "errors": dict(self.errors),
                "latency_ms": lat,
                "swaps": {"accepted": self.swaps_accepted, "rejected": sum(self.swaps_rejected.values()),
                          "rejected_by_reason": dict(self.swaps_rejected)},
                "uncertain": {"sent": self.uncertain_sent, "dropped": sum(self.uncertain_dropped.values()),
                              "dropped_by_cause": dict(self.uncertain_dropped)},
                "requests": {"received": self.requests_received, "served_frames": self.requests_served,
                             "refused": dict(self.requests_refused)},
            }

    def request(self, outcome: str) -> None:
        """A discovery request: ``received``, ``served`` (one frame forwarded whole) or a refusal cause."""
        with self._lock:
            if outcome == "received":
                self.requests_received += 1
            elif outcome == "served":
                self.requests_served += 1
            else:
                self.requests_refused[outcome] += 1
