"""Counters, rates and latency percentiles behind the status queryable.

Every problem is counted by kind and logged once per kind (with its reason), so a camera
that sends garbage at 30 Hz fills a counter, not the log.

Per camera, every frame the subscriber received ends in exactly one place, so that once
the camera is idle ``frames_received = frames_out + Σ frame_errors + stale_skipped``:

- ``stale_skipped``: replaced in the one-frame mailbox before the worker took it (counted by
  the mailbox itself, whatever the frames' ``seq`` or how many publishers there are);
- ``frame_errors[kind]``: taken and refused (bad input, or a failure while serving it);
- ``frames_out``: taken and answered with one affordance message.

Problems that do not end a frame (a bad ROI box, an ROI message, a bundle) are counted in
``errors`` only.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import numpy as np

from a4d_edge.ratelog import RateLimitedLog

from . import native_log

log = logging.getLogger("a4d_edge.runtime")


class OnceLogger:
    """Log each kind at WARNING at most once per ``interval_s`` (the next says how many were quiet), the rest at DEBUG.

    Refused input is logged with its reason without a flood: a robot fed malformed messages
    all day logs one line per kind a minute; status counts every one.
    """

    def __init__(self, logger: logging.Logger = log, interval_s: float = 60.0):
        self._limited = RateLimitedLog(logger, interval_s)
        self._log = logger

    def __call__(self, kind: str, msg: str, *args: object) -> None:
        every = f" (counted in status; logged at most once per {self._limited.interval_s:g} s)"
        if not self._limited.warn(kind, "[%s] " + msg + every, kind, *args):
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
        self.frames_received = 0  # delivered to the subscriber
        self.frames_in = 0  # taken up by the worker
        self.frames_out = 0  # answered
        self.stale_skipped = 0  # replaced unread
        self.frame_errors: collections.Counter[str] = collections.Counter()  # taken and refused, by kind
        self.errors = 0  # every error attributed to this camera (frames, boxes, ROI messages)
        self.rois_received = 0
        self.rate_in = RateMeter()
        self.rate_out = RateMeter()

    def to_dict(self) -> dict[str, Any]:
        return {"in_hz": round(self.rate_in.rate(), 3), "out_hz": round(self.rate_out.rate(), 3),
                "frames_received": self.frames_received, "frames_in": self.frames_in,
                "frames_out": self.frames_out, "stale_skipped": self.stale_skipped,
                "frame_errors": dict(self.frame_errors), "errors": self.errors,
                "rois_received": self.rois_received}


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
        self.duplicate_by: collections.Counter[str] = collections.Counter()  # which dedup rule (forward.Dedup)
        self.audit_sent = 0  # confident crops forwarded as reason "audit", counted apart
        self.audit_dropped: collections.Counter[str] = collections.Counter()
        # crops the forwarder could not deliver (no route, put failed), by cause; held per camera
        # until the route is back (resent) or pushed out by newer ones (evicted, dropped "undelivered")
        self.undelivered: collections.Counter[str] = collections.Counter()
        self.undelivered_held: collections.Counter[str] = collections.Counter()  # camera → crops held now
        self.undelivered_resent = 0
        self.undelivered_evicted = 0
        self.keep_undelivered = 0  # crops held per camera at most (limits.keep_undelivered)
        self.requests_received = 0
        self.requests_served = 0
        self.requests_refused: collections.Counter[str] = collections.Counter()
        self.log_once = OnceLogger()

    def error(self, kind: str, detail: str, camera: str | None = None) -> None:
        """A problem that does not end a frame (a box, an ROI message, a bundle, the forwarder)."""
        with self._lock:
            self.errors[kind] += 1
            if camera is not None:
                self.cameras[camera].errors += 1
        self.log_once(kind, "%s%s", f"camera {camera}: " if camera else "", detail)

    def declare_camera(self, camera: str) -> None:
        """List a configured camera in status before its first frame arrives."""
        with self._lock:
            self.cameras[camera]  # noqa: B018 - the defaultdict creates its zero counters

    def frame_failed(self, camera: str, kind: str, detail: str) -> None:
        """A frame the worker took ends here, refused under ``kind`` (never also served)."""
        with self._lock:
            self.errors[kind] += 1
            cs = self.cameras[camera]
            cs.errors += 1
            cs.frame_errors[kind] += 1
        self.log_once(kind, "camera %s: %s", camera, detail)

    def frame_unserved(self, camera: str, kind: str, detail: str) -> None:
        """A frame counted as served whose message could not be sent after all: moved to ``kind``."""
        with self._lock:
            self.errors[kind] += 1
            cs = self.cameras[camera]
            cs.frames_out -= 1
            cs.errors += 1
            cs.frame_errors[kind] += 1
        self.log_once(kind, "camera %s: %s", camera, detail)

    def frame_received(self, camera: str, replaced: bool) -> None:
        """The subscriber got a frame; ``replaced``: it pushed out one the worker never took."""
        with self._lock:
            cs = self.cameras[camera]
            cs.frames_received += 1
            if replaced:
                cs.stale_skipped += 1

    def rois_received(self, camera: str) -> None:
        with self._lock:
            self.cameras[camera].rois_received += 1

    def frame_in(self, camera: str) -> None:
        """The worker took a frame up (it ends in ``frames_out`` or ``frame_errors``)."""
        with self._lock:
            cs = self.cameras[camera]
            cs.frames_in += 1
            cs.rate_in.tick()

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

    def uncertain(self, sent: bool, cause: str | None = None, audit: bool = False, rule: str | None = None) -> None:
        """A forwarded crop sent or dropped (``cause``); ``audit``: an audit crop; ``rule``: the dedup rule."""
        with self._lock:
            if audit:
                if sent:
                    self.audit_sent += 1
                else:
                    self.audit_dropped[cause or "unknown"] += 1
            elif sent:
                self.uncertain_sent += 1
            else:
                self.uncertain_dropped[cause or "unknown"] += 1
            if rule is not None and not sent and not audit:
                self.duplicate_by[rule] += 1

    def undelivered_held_crop(self, camera: str, cause: str) -> None:
        """A crop found no route (``no_route``) or its put failed (``put_failed``): now held for ``camera``."""
        with self._lock:
            self.undelivered[cause] += 1
            self.undelivered_held[camera] += 1

    def undelivered_evicted_crop(self, camera: str, audit: bool) -> None:
        """A held crop pushed out by a newer one: dropped for good, cause ``undelivered``."""
        with self._lock:
            self.undelivered_held[camera] -= 1
            self.undelivered_evicted += 1
            (self.audit_dropped if audit else self.uncertain_dropped)["undelivered"] += 1

    def undelivered_resent_crop(self, camera: str, audit: bool) -> None:
        """A held crop published once its route was back: counted as sent now."""
        with self._lock:
            self.undelivered_held[camera] -= 1
            self.undelivered_resent += 1
            if audit:
                self.audit_sent += 1
            else:
                self.uncertain_sent += 1

    def latency(self) -> dict[str, Any]:
        with self._lock:
            lat = np.asarray(self.latency_ms, dtype=np.float64)
        if lat.size == 0:
            return {"p50": None, "p99": None, "n": 0}
        return {"p50": round(float(np.percentile(lat, 50)), 3), "p99": round(float(np.percentile(lat, 99)), 3),
                "n": int(lat.size)}

    def snapshot(self) -> dict[str, Any]:
        lat = self.latency()
        cap = native_log.current()  # decoder messages, when this process captures its stderr
        with self._lock:
            snap: dict[str, Any] = {
                "uptime_s": round(time.monotonic() - self.started, 3),
                "cameras": {name: cs.to_dict() for name, cs in self.cameras.items()},
                "errors": dict(self.errors),
                "latency_ms": lat,
                "swaps": {"accepted": self.swaps_accepted, "rejected": sum(self.swaps_rejected.values()),
                          "rejected_by_reason": dict(self.swaps_rejected)},
                "uncertain": {"sent": self.uncertain_sent, "dropped": sum(self.uncertain_dropped.values()),
                              "dropped_by_cause": dict(self.uncertain_dropped),
                              "duplicate_by": dict(self.duplicate_by),
                              "audit": {"sent": self.audit_sent, "dropped": sum(self.audit_dropped.values()),
                                        "dropped_by_cause": dict(self.audit_dropped)},
                              "undelivered": {"crops": sum(self.undelivered.values()),
                                              "by_cause": dict(self.undelivered),
                                              "held": sum(self.undelivered_held.values()),
                                              "held_by_camera": {c: n for c, n in self.undelivered_held.items() if n},
                                              "resent": self.undelivered_resent,
                                              "evicted": self.undelivered_evicted,
                                              "keep_per_camera": self.keep_undelivered}},
                "requests": {"received": self.requests_received, "served_frames": self.requests_served,
                             "refused": dict(self.requests_refused)},
            }
        if cap is not None:
            snap["native_stderr"] = cap.snapshot()
        return snap

    def request(self, outcome: str) -> None:
        """A discovery request: ``received``, ``served`` (one frame forwarded whole) or a refusal cause."""
        with self._lock:
            if outcome == "received":
                self.requests_received += 1
            elif outcome == "served":
                self.requests_served += 1
            else:
                self.requests_refused[outcome] += 1
