"""A planner's requests to forward every crop of a camera's next frames to discovery."""

from __future__ import annotations

import threading
import time


class DiscoveryRequests:
    """Per camera: frames still to forward whole, their task, and when the last request was accepted."""

    def __init__(self, max_frames: int, min_interval_s: float):
        self.max_frames = max_frames
        self.min_interval_s = min_interval_s
        self._pending: dict[str, tuple[int, str | None, float]] = {}
        self._lock = threading.Lock()

    def accept(self, camera: str, frames: int, task: str | None) -> int | None:
        """Record a request; → the frames granted (cut to ``max_frames``), or None when rate-limited."""
        now = time.monotonic()
        granted = min(int(frames), self.max_frames)
        with self._lock:
            _, _, last = self._pending.get(camera, (0, None, -1e9))
            if now - last < self.min_interval_s:
                return None
            self._pending[camera] = (granted, task, now)
        return granted

    def take(self, camera: str) -> tuple[bool, str | None]:
        """For one served frame: (whether its crops are requested, the request's task)."""
        with self._lock:
            left, task, last = self._pending.get(camera, (0, None, -1e9))
            if left <= 0:
                return False, None
            self._pending[camera] = (left - 1, task, last)
        return True, task


__all__ = ["DiscoveryRequests"]
