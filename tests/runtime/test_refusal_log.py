"""Refused input is logged with its reason, rate-limited per kind: the first at WARNING, the rest of
the interval at DEBUG, and the next interval's first WARNING says how many were not shown."""

from __future__ import annotations

import logging

import pytest

from a4d_edge import ratelog
from a4d_edge.runtime.status import OnceLogger

pytestmark = pytest.mark.lean


def test_each_kind_warns_once_per_interval_and_counts_the_quiet_ones(caplog, monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(ratelog.time, "monotonic", lambda: now[0])
    caplog.set_level(logging.DEBUG, logger="a4d_edge.runtime")
    once = OnceLogger(logging.getLogger("a4d_edge.runtime"), interval_s=60.0)
    for i in range(5):
        once("bad_jpeg", "camera %s: truncated JPEG %d", "cam0", i)
    once("bad_rois", "camera %s: not JSON", "cam0")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == ["[bad_jpeg] camera cam0: truncated JPEG 0 (counted in status; logged at most once per 60 s)",
                        "[bad_rois] camera cam0: not JSON (counted in status; logged at most once per 60 s)"]
    assert sum(r.levelno == logging.DEBUG and "truncated JPEG" in r.getMessage() for r in caplog.records) == 4
    caplog.clear()
    now[0] += 61
    once("bad_jpeg", "camera %s: truncated JPEG %d", "cam0", 5)
    (msg,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "truncated JPEG 5" in msg and "(4 more like it not shown in the last 60 s)" in msg
