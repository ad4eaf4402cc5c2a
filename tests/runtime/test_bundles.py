"""No bundle is lost without a word: bursts coalesce per lineage, every drop is acked with its reason."""

import json
import time

import pytest

from a4d_edge import bundle as B
from a4d_edge.contract import ack_key, bundle_key
from a4d_edge.errors import RejectReason
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.runtime.active import ActiveSlot, builtin_active
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.runtime.status import Stats
from a4d_edge.runtime.swap import BundleManager, read_claim
from helpers.runtime import BLOCK, Collector, free_port, make_bundle, status

pytestmark = pytest.mark.lean
N_BURST = 40
ACKS = ack_key("r1")


def test_a_burst_of_40_ends_with_the_newest_active_and_every_bundle_acked(peer, start_runtime):
    port = free_port()
    with start_runtime(port, keys=[peer.pub]) as (rt, session):
        col = Collector(session, "r1")
        pub = session.declare_publisher(bundle_key("peer1", "base"), congestion_control=BLOCK)
        bundles = [make_bundle(peer.key, 2 + i, seed=i) for i in range(N_BURST)]
        for b in bundles:  # back to back, faster than the swap thread decides
            pub.put(b.pack())
        assert col.wait(lambda: len(col.of(ACKS)) >= N_BURST, 30), rt.log()
        st = status(session, "r1")
        acks = col.json_of(ACKS)
    newest = 1 + N_BURST
    assert st["active"]["version"] == newest
    by_version: dict[int, list[dict]] = {}
    for a in acks:
        by_version.setdefault(a["version"], []).append(a)
    assert sorted(by_version) == list(range(2, newest + 1))  # every one acked ...
    assert all(len(v) == 1 for v in by_version.values())  # ... exactly once
    assert by_version[newest][0]["accepted"] is True
    superseded = [a for a in acks if a["reason"] == "superseded"]
    accepted = [a for a in acks if a["accepted"]]
    assert len(superseded) + len(accepted) == N_BURST and len(superseded) >= N_BURST - 4, acks
    assert all(a["bundle_id"] and a["detail"] for a in superseded)
    assert st["swaps"]["rejected_by_reason"].get("superseded") == len(superseded)
    assert "bundle_queue_full" not in st["errors"]


@pytest.fixture()
def manager(tmp_path, toy_graph):
    key = SigningKey.generate()
    slot = ActiveSlot(builtin_active(InferenceEngine(toy_graph), None))
    acks: list[tuple] = []
    m = BundleManager(slot, TrustedKeys([key.public]), Stats(), state_dir=tmp_path, tau=None, threads=0,
                      ack=lambda *a: acks.append(a), max_bytes=64 << 20, queue_size=2)
    yield m, key, acks
    m.stop()


def test_queue_full_and_superseded_are_acked_and_garbage_never_raises(manager):
    m, key, acks = manager
    other = SigningKey.generate()  # untrusted: its claims coalesce nothing
    # three lineages while the swap thread is not running: two fit the queue, the third is acked queue_full
    a2, a3 = make_bundle(key, 2, lineage="a"), make_bundle(key, 3, lineage="a")
    b4, c5 = make_bundle(key, 4, lineage="b"), make_bundle(key, 5, lineage="c")
    rogue = make_bundle(other, 9, lineage="b")
    for b in (a2, a3, b4, c5, rogue):
        m.offer(b.pack(), "t")
    m.offer(a3.pack(), "t")  # the same bundle again (a peer's cache replayed): queued once, acked once
    assert m.pending == 2
    m.start()
    deadline = time.monotonic() + 10
    while len(acks) < 5 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)
    # (accepted, bundle_id, version, kind, reason, detail)
    got = {a[1]: a[4] or "accepted" for a in acks}
    assert got == {a2.bundle_id: "superseded", a3.bundle_id: "accepted", b4.bundle_id: "accepted",
                   c5.bundle_id: "queue_full", rogue.bundle_id: "queue_full"}, acks
    assert len(acks) == 5 and m.slot.active.version == 4
    # a manifest nested too deeply for the JSON parser, truncated headers, anything: acked, never raised
    nested = (B.MAGIC + (1).to_bytes(4, "little") + len(B.MANIFEST).to_bytes(2, "little") + B.MANIFEST.encode()
              + (200_000).to_bytes(8, "little") + b"[" * 100_000 + b"]" * 100_000)
    n = len(acks)
    for data in (nested, B.MAGIC, b"", B.MAGIC + b"\xff" * 64):
        assert m.consider(data, "fuzz") is False
    assert len(acks) == n + 4 and all(a[0] is False for a in acks[n:])
    assert read_claim(nested).ident == (None, None, None)
    assert {a[4] for a in acks[n:]} <= {r.value for r in RejectReason}
    assert json.dumps([a[5] for a in acks[n:]])  # details are text


def test_bytes_sent_again_after_their_decision_get_the_same_decision_again(manager):
    """A resender (a second push, a peer's cache) always learns what happened, and nothing is decided twice."""
    m, key, acks = manager
    good, stale = make_bundle(key, 3), make_bundle(key, 2)
    assert m.consider(good.pack(), "t") is True
    assert m.consider(stale.pack(), "t") is False  # not_newer than v3
    swaps = (m.stats.swaps_accepted, dict(m.stats.swaps_rejected))
    assert m.consider(good.pack(), "again") is False and m.consider(stale.pack(), "again") is False
    first, second = acks[:2], acks[2:]
    assert len(second) == 2
    for (acc1, id1, v1, _, r1, _), (acc2, id2, v2, _, r2, d2) in zip(first, second, strict=True):
        assert (acc1, id1, v1, r1) == (acc2, id2, v2, r2) and d2.startswith("already decided: ")
    assert second[0][0] is True and second[1][4] == "not_newer"
    assert (m.stats.swaps_accepted, dict(m.stats.swaps_rejected)) == swaps  # counted once
    assert m.slot.active.version == 3
