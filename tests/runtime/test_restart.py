"""Persistence, restart, rollback and the start-up bundle query, through real Zenoh."""

import pytest
import zenoh

from a4d_edge.contract import ack_key, affordance_key, bundle_key
from a4d_edge.runtime.swap import ACTIVE_FILE
from a4d_edge.zenoh_config import ZenohSettings, build_config
from helpers.runtime import Collector, free_port, make_bundle, put_frame, status

pytestmark = pytest.mark.lean
BUNDLE_KEY = bundle_key("peer1", "base")
ACKS, AFFORDANCES = ack_key("r1"), affordance_key("r1", "cam0")


def _push(session, col, data, version, accepted=True, timeout=5.0):
    n = len(col.of(ACKS))
    session.put(BUNDLE_KEY, data)
    assert col.wait(lambda: len(col.of(ACKS)) > n, timeout)
    ack = col.json_of(ACKS)[-1]
    assert ack["accepted"] is accepted and ack["version"] == version, ack
    return ack


def _served_version(session, col, seq):
    put_frame(session, "r1", "cam0", seq, fmt="jpeg", rois=False)
    assert col.wait(lambda: any(m["seq"] == seq for m in col.json_of(AFFORDANCES)), 5)
    return next(m for m in col.json_of(AFFORDANCES) if m["seq"] == seq)["bundle"]["version"]


def test_restart_resumes_and_rollback_needs_a_signed_rollback(tmp_path, peer, start_runtime):
    key = peer.key
    state = tmp_path / "state"
    port = free_port()
    kw = dict(keys=[peer.pub], state_dir=state)
    with start_runtime(port, name="a", **kw) as (rt, s):
        col = Collector(s, "r1")
        _push(s, col, make_bundle(key, 3).pack(), 3)
        assert _served_version(s, col, 1) == 3
    assert (state / ACTIVE_FILE).exists()
    with start_runtime(port, name="b", **kw) as (rt, s):
        col = Collector(s, "r1")
        assert status(s, "r1")["active"]["version"] == 3
        assert _served_version(s, col, 1) == 3
        assert "resumed persisted bundle" in rt.log()
        ack = _push(s, col, make_bundle(key, 2).pack(), 2, accepted=False)
        assert ack["reason"] == "not_newer" and ack["active"]["version"] == 3
        _push(s, col, make_bundle(key, 2, rollback=True).pack(), 2)
        assert _served_version(s, col, 2) == 2
    with start_runtime(port, name="c", **kw) as (rt, s):
        assert status(s, "r1")["active"]["version"] == 2  # the rollback was persisted
    # a persisted file that no longer verifies: built-in head, counted, still serving
    data = bytearray((state / ACTIVE_FILE).read_bytes())
    data[-5] ^= 0xFF
    (state / ACTIVE_FILE).write_bytes(bytes(data))
    with start_runtime(port, name="d", **kw) as (rt, s):
        col = Collector(s, "r1")
        st = status(s, "r1")
        assert st["active"]["kind"] == "builtin" and st["errors"]["persisted_bundle_rejected"] == 1
        assert _served_version(s, col, 1) == 1


def test_start_up_query_fetches_the_newest_bundle(peer, start_runtime):
    """A discovery peer answers the runtime's session.get with its cached bundle."""
    peer_port, port = free_port(), free_port()
    b = make_bundle(peer.key, 4, k=6)
    discovery = zenoh.open(build_config(ZenohSettings(listen=[f"tcp/127.0.0.1:{peer_port}"])))
    try:
        q = discovery.declare_queryable(BUNDLE_KEY, lambda query: query.reply(BUNDLE_KEY, b.pack()))
        with start_runtime(port, keys=[peer.pub], settings={"query_timeout_s": 3.0}, connect_to=peer_port) as (rt, s):
            col = Collector(s, "r1")
            ok = col.wait(lambda: status(s, "r1")["active"]["version"] == 4, 8)
            assert ok, rt.log()
            assert status(s, "r1")["active"]["names"] == list(b.names)
        del q
    finally:
        discovery.close()
