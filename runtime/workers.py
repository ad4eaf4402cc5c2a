"""Stopping a queue-draining worker thread: the one way both background workers end."""

from __future__ import annotations

import contextlib
import queue
import threading
from typing import Any


def stop_worker(stop: threading.Event, q: queue.Queue[Any], thread: threading.Thread | None, timeout_s: float) -> None:
    """Set ``stop``, wake the worker with a ``None`` sentinel (if the queue has room), join it."""
    stop.set()
    with contextlib.suppress(queue.Full):  # a full queue means the worker is awake anyway and will see ``stop``
        q.put_nowait(None)
    if thread is not None and thread.ident is not None:  # a node closed before start() has nothing to join
        thread.join(timeout=timeout_s)
