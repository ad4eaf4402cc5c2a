"""Hot-swaps under a 30 Hz stream through real Zenoh: no frame lost, versions in order."""

import json
import threading
import time

import pytest

from a4d_edge import schema
from a4d_edge.contract import ack_key, affordance_key, bundle_key
from helpers.runtime import Collector, free_port, make_bundle, put_frame, status
from helpers.toy import TOY_GRAPH
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
N_SWAPS = 10
ACKS, AFFORDANCES = ack_key("r1"), affordance_key("r1", "cam0")


def test_ten_hot_swaps_lose_no_frame(peer, start_runtime):
    key = peer.key
    port = free_port()
    with start_runtime(port, keys=[peer.pub]) as (rt, session):
        col = Collector(session, "r1")
        stop = threading.Event()
        sent = []

        def camera():
            t0 = time.monotonic()
            for seq in range(100000):
                if stop.is_set() or time.monotonic() - t0 > 60:
                    return
                put_frame(session, "r1", "cam0", seq, fmt="jpeg", rois=seq % 2 == 0)
                sent.append(seq)
                time.sleep(max(0.0, t0 + (seq + 1) / 30 - time.monotonic()))

        cam = threading.Thread(target=camera, daemon=True)
        cam.start()
        ks = {}
        try:
            assert col.wait(lambda: len(col.of(AFFORDANCES)) > 5, timeout=10)
            bundle_pub = session.declare_publisher(bundle_key("peer1", "base"))
            for i in range(N_SWAPS):
                version = 2 + i
                k = (8, 5, 12, 3)[i % 4]
                model = TOY_GRAPH.read_bytes() if i == 4 else None  # one model bundle: new session
                b = make_bundle(key, version, k=k, seed=i, model_onnx=model)
                ks[version] = (k, b.kind)
                bundle_pub.put(b.pack())
                assert col.wait(lambda v=version: any(a["version"] == v for a in col.json_of(ACKS)),
                                timeout=10), rt.log()
                # frames flow under the new version before the next swap (6 of them: the stream runs through)
                assert col.wait(lambda v=version: sum(m["bundle"]["version"] == v for m in col.json_of(AFFORDANCES))
                                >= 6, timeout=20), rt.log()
        finally:
            stop.set()
            cam.join(5)

        def drained() -> dict | None:
            """The status once every frame taken up has produced a message that reached the collector."""
            st = status(session, "r1")
            cs = st["cameras"]["cam0"]
            taken = cs["frames_received"] == len(sent) and cs["frames_in"] == cs["frames_out"]
            return st if taken and cs["frames_out"] == len(col.of(AFFORDANCES)) else None

        st = wait_until(drained, 20, "every frame taken up served and received")
        items = list(col.items)
    acks = [json.loads(p) for key_, p, _ in items if key_ == ACKS]
    assert [a["accepted"] for a in acks] == [True] * N_SWAPS, acks
    assert [a["version"] for a in acks] == list(range(2, 2 + N_SWAPS))
    for a in acks:
        schema.validate(schema.ACK, a)
    cs = st["cameras"]["cam0"]
    assert st["errors"] == {}, st
    assert cs["frames_in"] == cs["frames_out"], st
    assert st["swaps"] == {"accepted": N_SWAPS, "rejected": 0, "rejected_by_reason": {}}
    assert st["active"]["version"] == 1 + N_SWAPS
    # every frame taken up produced a message, and after each ack only the new version
    versions = [1] + list(range(2, 2 + N_SWAPS)) + [None]
    current = 0  # index into versions of the last acked one
    n_msgs = 0
    for key_, payload, _ in items:
        if key_ == ACKS:
            current = versions.index(json.loads(payload)["version"])
            continue
        if key_ != AFFORDANCES:
            continue
        msg = json.loads(payload)
        n_msgs += 1
        schema.validate(schema.AFFORDANCE, msg)
        v = msg["bundle"]["version"]
        assert v in (versions[current], versions[current + 1]), (v, versions[current])
        if v > 1:
            k, kind = ks[v]
            assert len(msg["names"]) == k and msg["bundle"]["kind"] == kind
            assert all(len(c["prob"]) == k for c in msg["crops"])
    assert n_msgs == cs["frames_out"] and cs["frames_received"] == len(sent)
    assert n_msgs + cs["stale_skipped"] == len(sent)  # every frame answered or replaced unread, none lost
    assert n_msgs >= 60  # the stream really ran through the swaps (≈ 3 s at 30 Hz)
