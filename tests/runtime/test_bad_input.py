"""Bad input of every kind through real Zenoh: skipped, counted, logged once, still serving."""

import json
import subprocess
import time

import cv2
import numpy as np
import pytest
import zenoh

from a4d_edge import schema
from a4d_edge.bundle import SIGNATURE, pack
from a4d_edge.contract import ack_key, affordance_key, bundle_key, image_key, rois_key
from a4d_edge.keys import SigningKey
from helpers.runtime import (
    BLOCK,
    Collector,
    encode,
    free_port,
    make_bundle,
    npy,
    put_frame,
    resign,
    scene,
    start_helper,
    status,
)

pytestmark = pytest.mark.lean
LIMIT = 200_000
ACKS, AFFORDANCES = ack_key("r1"), affordance_key("r1", "cam0")


def _frame_cases():
    jpeg = encode(scene(1), "jpeg")
    png16 = cv2.imencode(".png", (np.ones((40, 40, 3)) * 4000).astype(np.uint16))[1].tobytes()
    big = np.random.default_rng(0).integers(0, 256, (400, 400, 3), dtype=np.uint8)
    return [  # (kind, payload, zenoh encoding, attachment)
        ("bad_image", jpeg[: len(jpeg) // 2], "image/jpeg", {"seq": 1}),
        ("bad_image", b"\xff\xd8\xff\xe0" + b"\x13" * 500 + b"\xff\xd9", "image/jpeg", None),
        ("bad_depth", png16, "image/png", None),
        ("bad_raw_size", b"\x00" * 1000, "image/x-raw;rgb8", {"width": 40, "height": 40}),
        ("payload_too_large", big.tobytes(), "image/x-raw;rgb8", {"width": 400, "height": 400}),
        ("bad_attachment", encode(scene(1), "png"), "image/png", "not json"),
        ("unknown_encoding", b"hello world", "text/plain", None),
    ]


def _bundle_cases(key, other):
    good = make_bundle(key, 5)
    f = good.files
    sig_flipped = dict(f)
    sig_flipped[SIGNATURE] = bytes([f[SIGNATURE][0] ^ 1]) + f[SIGNATURE][1:]
    packed = pack(f)
    return [  # (reason, bytes)
        ("bad_arrays", pack(resign(f, key, {"axis_pos.npy": npy(np.full((8, 16), np.nan))}))),
        ("bad_arrays", pack(resign(f, key, {"axis_neg.npy": npy(np.ones((8, 12)))}))),
        ("bad_signature", pack(sig_flipped)),
        ("malformed", b"\x00garbage" * 100),
        ("truncated", packed[: len(packed) // 2]),
        ("untrusted_key", make_bundle(other, 6).pack()),
        ("dim_mismatch", make_bundle(key, 7, dim=12).pack()),
        ("smoke_failed", pack(resign(f, key, {"axis_pos.npy": npy(np.full((8, 16), 3e38)),
                                              "axis_neg.npy": npy(np.full((8, 16), -3e38))}))),
    ]


def _poll(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_every_bad_input_is_skipped_and_counted(peer, start_runtime):
    key, other = peer.key, SigningKey.generate()
    port = free_port()
    settings = {"limits": {"max_payload_bytes": LIMIT, "roi_wait_ms": 100}}
    bundles = bundle_key("p", "base")
    with start_runtime(port, keys=[peer.pub], settings=settings) as (rt, session):
        col = Collector(session, "r1")
        seq = [100]

        def served_after() -> None:
            """A good frame right after the bad input still produces its message."""
            seq[0] += 1
            s = seq[0]
            put_frame(session, "r1", "cam0", s, fmt="png", rois=False)
            assert col.wait(lambda: any(m["seq"] == s for m in col.json_of(AFFORDANCES)), 5), rt.log()

        served_after()
        # a good bundle first: everything bad below must leave v2 active
        session.put(bundles, make_bundle(key, 2).pack())
        assert col.wait(lambda: any(a["accepted"] for a in col.json_of(ACKS)), 5), rt.log()
        for _round in range(2):
            for kind, payload, enc, att in _frame_cases():
                a = att if isinstance(att, str) or att is None else json.dumps(att)
                before = status(session, "r1")["errors"].get(kind, 0)
                session.put(image_key("r1", "cam0"), payload, encoding=zenoh.Encoding(enc), congestion_control=BLOCK,
                            attachment=None if a is None else a.encode())
                # newest-only: wait until the worker took the bad frame up before the next one
                assert _poll(lambda kind=kind, before=before: status(session, "r1")["errors"].get(kind, 0) > before), \
                    (kind, rt.log())
                served_after()
            # malformed and out-of-bounds ROIs
            bad_before = status(session, "r1")["errors"].get("bad_rois", 0)
            for rois in (b"{not json", json.dumps({"seq": 1, "boxes": "all"}).encode(),
                         json.dumps({"seq": 1, "boxes": [[0, 0, 1, 1]] * 100}).encode()):
                session.put(rois_key("r1", "cam0"), rois, congestion_control=BLOCK)
            # the camera worker parses ROI messages as they arrive: once these are counted, the
            # runtime has heard the detector, so the next frame waits for its ROIs
            assert _poll(lambda b=bad_before: status(session, "r1")["errors"].get("bad_rois", 0) >= b + 3), rt.log()
            seq[0] += 1
            s = seq[0]
            session.put(rois_key("r1", "cam0"), json.dumps(
                {"seq": s, "boxes": [[1000, 1000, 1100, 1100], [10, 10, 50, 50], [5, 5, 5, 80]]}).encode(),
                congestion_control=BLOCK)
            put_frame(session, "r1", "cam0", s, fmt="png", rois=False)
            assert col.wait(lambda s=s: any(m["seq"] == s for m in col.json_of(AFFORDANCES)), 5), rt.log()
            m = next(m for m in col.json_of(AFFORDANCES) if m["seq"] == s)
            assert [c["box"] for c in m["crops"]] == [[10, 10, 50, 50]] and m["rois"] == "detector"
        n_acks = len(col.of(ACKS))
        cases = _bundle_cases(key, other)
        for reason, data in cases + cases:
            session.put(bundles, data + (b"" if reason != "malformed" else bytes([len(col.items) % 7])))
            served_after()
        assert col.wait(lambda: len(col.of(ACKS)) >= n_acks + len(cases), 10)
        # a peer that disappears in the middle of sending a large bundle
        flood = start_helper("bundle_flood_peer", port, 24, stdout=subprocess.PIPE)
        try:
            assert flood.stdout.readline().strip() == "sending"
            time.sleep(0.15)
        finally:
            flood.kill()
            flood.wait(5)
        served_after()
        time.sleep(0.5)
        st = status(session, "r1")
        served_after()
        acks = col.json_of(ACKS)
        log = rt.log()
    schema.validate(schema.STATUS, st)
    assert rt.proc.returncode is None or rt.proc.returncode == 0
    assert st["active"]["version"] == 2 and st["active"]["kind"] == "axis"
    for kind, *_ in _frame_cases():
        assert st["errors"].get(kind, 0) >= 2, (kind, st["errors"])
    assert st["errors"]["bad_rois"] >= 6 and st["errors"]["bad_roi_box"] >= 4
    reasons = st["swaps"]["rejected_by_reason"]
    for reason, _ in _bundle_cases(key, other):
        assert reasons.get(reason, 0) >= 1, (reason, reasons)
    rejected = [a for a in acks if not a["accepted"]]
    assert {a["reason"] for a in rejected} >= {r for r, _ in cases}
    for a in acks:
        schema.validate(schema.ACK, a)
        if not a["accepted"]:
            assert a["active"]["version"] == 2 and a["detail"]
    # each kind is logged once (with its reason), then only counted
    for kind in {k for k, *_ in _frame_cases()} | {"bad_rois", "bad_roi_box"}:
        assert log.count(f"[{kind}]") == 1, (kind, log)
    for reason in {r for r, _ in cases}:
        assert log.count(f"[bundle_{reason}]") == 1, (reason, log)
    assert "Traceback" not in log
    cam = st["cameras"]["cam0"]
    # every frame taken ends served or refused under exactly one kind
    assert cam["frames_in"] == cam["frames_out"] + sum(cam["frame_errors"].values()), cam
    assert cam["frames_received"] == cam["frames_in"] + cam["stale_skipped"], cam
