"""The active bundle: one immutable :class:`Active` per swap, and the :class:`ActiveSlot` workers read.

A camera worker reads the slot once per frame (:meth:`ActiveSlot.use`), so a frame is
served wholly by one ``Active``; :meth:`ActiveSlot.install` (the bundle manager,
:mod:`.swap`) replaces it and waits until no frame is still served by an older one.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from a4d_edge.bundle import Bundle

from .engine import Head, InferenceEngine


@dataclass(frozen=True)
class Active:
    engine: InferenceEngine
    head: Head | None  # None: the graph's built-in head
    names: tuple[str, ...]
    tau: float
    bundle_id: str
    version: int
    kind: str  # "builtin" | "axis" | "model"
    fingerprint: str

    def ref(self) -> dict[str, Any]:
        return {"id": self.bundle_id, "version": int(self.version), "kind": self.kind}

    def describe(self) -> str:
        return (f"bundle {self.bundle_id or '<builtin>'} v{self.version} ({self.kind}), "
                f"K={len(self.names)} affordances {list(self.names)}, tau {self.tau}, "
                f"encoder {self.fingerprint[:16]}, input {self.engine.size}px")


def builtin_active(engine: InferenceEngine, tau: float | None) -> Active:
    info = engine.info
    return Active(engine=engine, head=None, names=tuple(info.affordances),
                  tau=float(tau if tau is not None else info.tau_default), bundle_id=info.bundle_id or "builtin",
                  version=int(info.bundle_version), kind="builtin", fingerprint=info.fingerprint)


def active_from_bundle(engine: InferenceEngine, b: Bundle, tau: float | None) -> Active:
    head = Head(b.axes, b.tables, version=b.version, bundle_id=b.bundle_id)
    return Active(engine=engine, head=head, names=tuple(b.names), tau=float(tau if tau is not None else b.tau_default),
                  bundle_id=b.bundle_id, version=b.version, kind=b.kind, fingerprint=engine.info.fingerprint)


class ActiveSlot:
    """The one reference workers read; ``install`` swaps it and waits for in-flight frames."""

    def __init__(self, active: Active):
        self._active = active
        self._cond = threading.Condition()
        self._busy: dict[str, Active] = {}

    @property
    def active(self) -> Active:
        return self._active

    @contextlib.contextmanager
    def use(self, worker: str) -> Iterator[Active]:
        with self._cond:
            a = self._active
            self._busy[worker] = a
        try:
            yield a
        finally:
            with self._cond:
                self._busy.pop(worker, None)
                self._cond.notify_all()

    def install(self, new: Active, timeout_s: float = 5.0) -> bool:
        """Swap; True once no frame is still being served by an older Active."""
        with self._cond:
            self._active = new
            return self._cond.wait_for(lambda: all(b is new for b in self._busy.values()), timeout_s)


__all__ = ["Active", "ActiveSlot", "active_from_bundle", "builtin_active"]
