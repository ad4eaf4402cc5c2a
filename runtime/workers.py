"""Stopping a queue-draining worker thread: the one way both background workers end."""

from __future__ import annotations

import queue
import threading


def stop_worker(stop: threading.Event, q: queue.Queue, thread: threading.Thread | None, timeout_s: float) -> None:
    """Set ``stop``, wake the worker with a ``None`` sentinel (if the queue has room), join it."""
    stop.set()
    try:
        q.put_nowait(None)
    except queue.Full:
        pass  # a full queue means the worker is awake anyway and will see ``stop``
    if thread is not None:
        thread.join(timeout=timeout_s)
