"""Bounded polling for tests: :func:`a4d_edge.procs.wait_until`, the one bounded wait (it raises
``TimeoutError`` naming what it waited for)."""

from __future__ import annotations

from a4d_edge.procs import wait_until as wait_until
