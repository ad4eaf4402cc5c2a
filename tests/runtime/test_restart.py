"""Persistence, restart, rollback and the start-up bundle query, through real Zenoh."""

import json

from a4d_edge.keys import SigningKey
from rt_helpers import Collector, client_session, free_port, make_bundle, put_frame, running, save_pub, status

BUNDLE_KEY = "a4d/discovery/peer1/bundle/base"


def _push(session, col, data, version, accepted=True, timeout=5.0):
    n = len(col.of("runtime/ack"))
    session.put(BUNDLE_KEY, data)
    assert col.wait(lambda: len(col.of("runtime/ack")) > n, timeout)
    ack = col.json_of("runtime/ack")[-1]
    assert ack["accepted"] is accepted and ack["version"] == version, ack
    return ack


def _served_version(session, col, seq):
    put_frame(session, "r1", "cam0", seq, fmt="jpeg", rois=False)
    assert col.wait(lambda: any(m["seq"] == seq for m in col.json_of("affordance/cam0")), 5)
    return next(m for m in col.json_of("affordance/cam0") if m["seq"] == seq)["bundle"]["version"]


def test_restart_resumes_and_rollback_needs_a_signed_rollback(tmp_path):
    key = SigningKey.generate()
    pub = save_pub(key, tmp_path / "peer.pub")
    state = tmp_path / "state"
    port = free_port()
    kw = dict(keys=[pub], state_dir=state)
    with running(tmp_path, port, name="a", **kw) as (rt, s):
        col = Collector(s, "r1")
        _push(s, col, make_bundle(key, 3).pack(), 3)
        assert _served_version(s, col, 1) == 3
    assert (state / "active.a4db").exists()
    with running(tmp_path, port, name="b", **kw) as (rt, s):
        col = Collector(s, "r1")
        assert status(s, "r1")["active"]["version"] == 3
        assert _served_version(s, col, 1) == 3
        assert "resumed persisted bundle" in rt.log()
        ack = _push(s, col, make_bundle(key, 2).pack(), 2, accepted=False)
        assert ack["reason"] == "not_newer" and ack["active"]["version"] == 3
        _push(s, col, make_bundle(key, 2, rollback=True).pack(), 2)
        assert _served_version(s, col, 2) == 2
    with running(tmp_path, port, name="c", **kw) as (rt, s):
        assert status(s, "r1")["active"]["version"] == 2  # the rollback was persisted
    # a persisted file that no longer verifies: built-in head, counted, still serving
    data = bytearray((state / "active.a4db").read_bytes())
    data[-5] ^= 0xFF
    (state / "active.a4db").write_bytes(bytes(data))
    with running(tmp_path, port, name="d", **kw) as (rt, s):
        col = Collector(s, "r1")
        st = status(s, "r1")
        assert st["active"]["kind"] == "builtin" and st["errors"]["persisted_bundle_rejected"] == 1
        assert _served_version(s, col, 1) == 1


def test_start_up_query_fetches_the_newest_bundle(tmp_path):
    """A discovery peer answers the runtime's session.get with its cached bundle."""
    key = SigningKey.generate()
    pub = save_pub(key, tmp_path / "peer.pub")
    peer_port, port = free_port(), free_port()
    b = make_bundle(key, 4, k=6)
    import zenoh

    from a4d_edge.zenoh_config import ZenohSettings, build_config

    peer = zenoh.open(build_config(ZenohSettings(listen=[f"tcp/127.0.0.1:{peer_port}"])))
    try:
        q = peer.declare_queryable(BUNDLE_KEY, lambda query: query.reply(BUNDLE_KEY, b.pack()))
        with running(tmp_path, port, keys=[pub], extra="query_timeout_s = 3.0\n", connect_to=peer_port) as (rt, s):
            col = Collector(s, "r1")
            ok = col.wait(lambda: status(s, "r1")["active"]["version"] == 4, 8)
            assert ok, rt.log()
            assert status(s, "r1")["active"]["names"] == list(b.names)
        del q
    finally:
        peer.close()
