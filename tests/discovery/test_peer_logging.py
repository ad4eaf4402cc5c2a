"""What the discovery peer's log says: a WARNING per kind of refused crop with its reason (one per
interval, however many arrive; wrong_encoder names both fingerprints and the fix), and a periodic
one-line INFO summary of crops, labels and verdicts. Real peer, real Zenoh on loopback."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import test_peer
from test_peer import ENCODER, RuleOracle, _jpeg, _meta, _robot_session, _status, _uncertain_publisher

from a4d_edge.discovery.peer import DiscoveryPeer, _Summary
from a4d_edge.method import l2_normalize
from helpers.wait import wait_until

setup = pytest.fixture(test_peer.setup.__wrapped__, name="setup")  # the same peer config, keys and base bundle
OTHER = "f" * 64


def _records(caplog, level: int, needle: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == level and needle in r.getMessage()]


def test_refused_crops_are_one_warning_per_kind_with_the_reason_and_a_summary_follows(setup, caplog):
    caplog.set_level(logging.INFO, logger="a4d_edge.discovery.peer")
    cfg = setup["cfg"]
    cfg.labeling.propose = False
    cfg.labeling.label_uncertain = False
    cfg.summary_interval_s = 0.5
    peer = DiscoveryPeer(cfg, oracle=RuleOracle({}))
    z = l2_normalize(np.ones(test_peer.DIM))
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        pub = _uncertain_publisher(robot)
        for i in range(5):  # five crops of another encoder, two without attachment, one good
            pub.put(_jpeg(i), attachment=json.dumps(_meta(i, z, f"w{i}", encoder=OTHER)).encode())
        for i in range(2):
            pub.put(_jpeg(10 + i))
        pub.put(_jpeg(20), attachment=json.dumps(_meta(20, z, "o20")).encode())
        wait_until(lambda: (s := _status(robot)) and s["intake"].get("rejected_wrong_encoder") == 5
                   and s["intake"].get("rejected_no_attachment") == 2 and s["store"]["crops"] == 1, 20,
                   "the refused and the good crops counted")
        summary = wait_until(lambda: [m for m in _records(caplog, logging.INFO, "crops stored") if "1 crops stored"
                                      in m], 20, "a summary with the stored crop")[0]
    finally:
        robot.close()
        peer.close()
    wrong = _records(caplog, logging.WARNING, "rejected_wrong_encoder")
    assert len(wrong) == 1, wrong  # one per kind per interval, not one per crop
    assert OTHER in wrong[0] and ENCODER in wrong[0] and "base_bundle" in wrong[0], wrong[0]
    missing = _records(caplog, logging.WARNING, "rejected_no_attachment")
    assert len(missing) == 1 and "has no attachment" in missing[0], missing
    assert "'wrong_encoder': 5" in summary and "'no_attachment': 2" in summary and "7 refused" in summary, summary
    assert "labels, verdicts:" in summary


def test_the_summary_counts_what_happened_since_the_last_one(caplog):
    caplog.set_level(logging.INFO)
    s = _Summary(logging.getLogger("a4d_edge.discovery.peer"), 60.0)
    t0 = s._at
    assert s.maybe_log({"stored": 3}, now=t0 + 30) is None  # not yet
    first = s.maybe_log({"stored": 3, "labels": 4, "candidates_accepted": 1, "bundles_pushed": 1}, now=t0 + 61)
    assert first is not None and first.startswith("last 61 s: 3 crops stored")
    assert "4 labels, verdicts: 1 accepted, 0 rejected, 0 insufficient evidence; 1 bundles pushed" in first
    second = s.maybe_log({"stored": 5, "labels": 4, "candidates_accepted": 1, "bundles_pushed": 1,
                          "insufficient_evidence": 2}, now=t0 + 122)
    assert second is not None and "2 crops stored" in second and " 0 labels" in second
    assert "0 accepted, 0 rejected, 2 insufficient evidence; 0 bundles pushed" in second
    assert _Summary(logging.getLogger("x"), 0).maybe_log({"stored": 1}, now=t0 + 1e6) is None  # 0 = never
