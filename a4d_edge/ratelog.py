"""Rate-limited log records: one per kind per interval, with the count of the quiet ones.

For messages that a peer on the network can cause at any rate (refused crops, malformed
frames, a failing oracle): the log says what is wrong without being flooded. Standard
library only: the runtime uses it.
"""

from __future__ import annotations

import collections
import logging
import threading
import time


class RateLimitedLog:
    """One record of each kind per ``interval_s`` on ``logger``; the next one says how many were not shown."""

    def __init__(self, logger: logging.Logger, interval_s: float = 60.0, level: int = logging.WARNING) -> None:
        self.logger, self.interval_s, self.level = logger, interval_s, level
        self._last: dict[str, float] = {}
        self._quiet: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def warn(self, kind: str, msg: str, *args: object) -> bool:
        """Log ``msg % args`` unless ``kind`` was logged in the last ``interval_s``; True if it was logged."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.interval_s:
                self._quiet[kind] += 1
                return False
            self._last[kind] = now
            quiet = self._quiet.pop(kind, 0)
        more = f" ({quiet} more like it not shown in the last {self.interval_s:.0f} s)" if quiet else ""
        self.logger.log(self.level, "%s%s", msg % args if args else msg, more)
        return True
