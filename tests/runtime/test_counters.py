"""Exact counters: every frame received ends served, refused under one kind, or replaced unread.

``stale_skipped`` is counted by the camera's inbox when a frame replaces one the worker has
not taken, so it does not depend on ``seq`` at all (none, repeated, 2^63 − 1) nor on how many
publishers share the camera; the identity ``received = served + Σ errors + stale`` is checked
after a mixed flood of 10,000 inputs from two publishers (sent in small bursts as fast as the
runtime takes them, bounded in time).
"""

import random

import pytest

from a4d_edge.reliability.harness import ROBOT, Camera
from a4d_edge.reliability.harness import status as client_status
from a4d_edge.reliability.runtime_phases import flood
from a4d_edge.runtime.rois import CameraInbox
from a4d_edge.runtime.status import Stats
from helpers.runtime import client_session, free_port

pytestmark = pytest.mark.lean
N_FLOOD = 10_000


def test_inbox_counts_replaced_frames_whatever_their_seq():
    stats = Stats()
    inbox = CameraInbox("cam0", stats, roi_capacity=2)
    for seq in (10 ** 30, 5, 5, None, 1 << 63):  # nothing the worker took: each replaces the last
        inbox.put_frame(((seq, b"frame"), lambda s: s))
    item, rois = inbox.take(0.01)
    assert item is not None and item[0][0] == 1 << 63 and rois == []
    for i in range(3):
        inbox.put_rois(b"r%d" % i)  # one over capacity: the oldest goes, counted
    inbox.put_frame(((1, b"f"), lambda s: s))
    item, rois = inbox.take(0.01)
    cam = stats.snapshot()["cameras"]["cam0"]
    assert rois == [b"r1", b"r2"] and item is not None
    assert cam["frames_received"] == 6 and cam["stale_skipped"] == 4 and cam["rois_received"] == 3
    assert stats.snapshot()["errors"] == {"roi_queue_full": 1}
    assert inbox.take(0.01) == (None, [])


def test_counter_identity_after_a_mixed_flood_from_two_publishers(start_runtime):
    port = free_port()
    with start_runtime(port, robot=ROBOT) as (rt, s1):
        s2 = client_session(port)
        try:
            cams = [Camera(s1), Camera(s2)]
            assert all(c.matched() for c in cams)
            r = flood(cams, lambda: client_status(s1), N_FLOOD, random.Random(7), time_limit_s=240)
            st = client_status(s1)
        finally:
            s2.close()
        log = rt.log()
    assert r["sent"] == N_FLOOD, r
    assert r["all_received"] and r["identity"], r
    # the flood really went through every path: served, several refusal kinds, and replaced frames
    assert r["served"] > 100 and r["stale"] > 100, r
    assert {"bad_image", "unknown_encoding", "bad_attachment", "bad_raw_size", "too_many_pixels",
            "bad_aspect_ratio"} <= set(r["error_kinds"]), r
    cam = st["cameras"]["cam0"]
    assert cam["frames_received"] == cam["frames_out"] + sum(cam["frame_errors"].values()) + cam["stale_skipped"]
    assert cam["stale_skipped"] < cam["frames_received"]  # a seq of 2^63 − 1 cannot inflate it
    assert "Traceback" not in log
