"""In-process pieces of the runtime: intake, ROIs, forwarding, swaps (schema and config have their own files)."""

import json

import cv2
import numpy as np
import pytest

from a4d_edge.bundle import pack
from a4d_edge.errors import InputRejected
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.runtime.active import ActiveSlot, builtin_active
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.runtime.forward import Dedup, TokenBucket
from a4d_edge.runtime.intake import frame_from_sample
from a4d_edge.runtime.rois import RoiBoard, crop_boxes, parse_rois
from a4d_edge.runtime.status import Stats
from a4d_edge.runtime.swap import ACTIVE_FILE, BundleManager, smoke_test
from helpers.runtime import encode, make_bundle, npy, resign, scene

pytestmark = pytest.mark.lean
LIMIT = 1 << 20


# ---------------------------------------------------------------- intake

def _frame(data, enc="", meta=None):
    att = None if meta is None else json.dumps(meta).encode()
    return frame_from_sample("c", data, enc, att, LIMIT)


def test_decode_every_encoding():
    img = scene(3)
    for fmt, enc in (("png", "image/png"), ("jpeg", "image/jpeg")):
        f = _frame(encode(img, fmt), enc, {"seq": 7})
        assert f.image.shape == img.shape and f.seq == 7 and f.encoding == fmt
    f = _frame(encode(img, "png"))  # magic bytes, no attachment
    np.testing.assert_array_equal(f.image, img)
    f = _frame(img.tobytes(), "image/x-raw;rgb8", {"width": 160, "height": 120})
    np.testing.assert_array_equal(f.image, img)
    f = _frame(img[:, :, ::-1].tobytes(), "", {"encoding": "bgr8", "width": 160, "height": 120})
    np.testing.assert_array_equal(f.image, img)


@pytest.mark.parametrize("make,kind", [
    (lambda: encode(scene(1), "jpeg")[:-300], "bad_image"),
    (lambda: b"\xff\xd8\xff" + b"\x00" * 100 + b"\xff\xd9", "bad_image"),
    (lambda: cv2.imencode(".png", np.zeros((8, 8, 3), np.uint16) + 1000)[1].tobytes(), "bad_depth"),
    (lambda: b"\x01" * 100, "unknown_encoding"),
    (lambda: b"\x00" * (LIMIT + 1), "payload_too_large"),
])
def test_bad_frames_are_named(make, kind):
    with pytest.raises(InputRejected) as e:
        _frame(make())
    assert e.value.kind == kind


def test_bad_raw_and_attachment():
    with pytest.raises(InputRejected) as e:
        _frame(b"\x00" * 100, "", {"encoding": "rgb8", "width": 10, "height": 10})
    assert e.value.kind == "bad_raw_size"
    with pytest.raises(InputRejected) as e:
        frame_from_sample("c", encode(scene(1), "png"), "", b"{not json", LIMIT)
    assert e.value.kind == "bad_attachment"
    with pytest.raises(InputRejected) as e:
        _frame(encode(scene(1), "png"), "", {"seq": -3})
    assert e.value.kind == "bad_attachment"


# ---------------------------------------------------------------- ROIs

def test_rois_parse_match_and_clamp():
    r = parse_rois(json.dumps({"seq": 4, "boxes": [[0, 0, 10, 10], [500, 500, 600, 600], [-5, -5, 20, 300]],
                               "task": "t"}).encode(), LIMIT, 8)
    board = RoiBoard()
    assert board.wait_for(4, 0.5) is None  # no detector heard yet: no wait
    board.put(r)
    assert board.wait_for(4, 0.01) is r and board.wait_for(4, 0.01) is None
    bad: list[tuple[str, str]] = []

    def on_bad(kind: str, detail: str) -> None:
        bad.append((kind, detail))

    mode, boxes = crop_boxes(r, None, 100, 50, on_bad)
    assert mode == "detector" and [b for b, _, _ in boxes] == [[0, 0, 10, 10], [0, 0, 20, 50]]
    assert [k for k, _ in bad] == ["bad_roi_box"]
    assert crop_boxes(None, [10, 10, 40, 40], 100, 50, on_bad)[0] == "crop"
    assert crop_boxes(None, None, 100, 50, on_bad) == ("frame", [([0, 0, 100, 50], None, None)])
    # a box thinner than the minimum side is skipped under its own kind, the others are kept
    thin = parse_rois(json.dumps({"seq": 5, "boxes": [[0, 0, 90, 3], [0, 0, 40, 40]]}).encode(), LIMIT, 8)
    bad.clear()
    assert [b for b, _, _ in crop_boxes(thin, None, 100, 50, on_bad, min_side=8)[1]] == [[0, 0, 40, 40]]
    assert [k for k, _ in bad] == ["roi_too_small"]
    for payload in (b"nope", b'{"seq": 1}', b'{"seq": 1, "boxes": [[1, 2, "x", 4]]}',
                    b'{"seq": 1, "boxes": [[0,0,1,1]], "object_ids": [1, 2]}'):
        with pytest.raises(InputRejected) as e:
            parse_rois(payload, LIMIT, 8)
        assert e.value.kind == "bad_rois"


# ---------------------------------------------------------------- forwarding primitives

def test_token_bucket_and_dedup():
    t = [0.0]

    def clock() -> float:
        return t[0]

    tb = TokenBucket(rate=2.0, burst=3, clock=clock)
    assert [tb.take() for _ in range(4)] == [True, True, True, False]
    t[0] = 0.5
    assert tb.take() and not tb.take()
    d = Dedup(window_s=1.0, threshold=0.99, clock=clock)
    e = np.ones(8, np.float32)
    assert not d.seen(e) and d.seen(e * 2) and not d.seen(-e)
    t[0] = 5.0
    assert not d.seen(e)  # window expired


# ---------------------------------------------------------------- swaps without Zenoh

@pytest.fixture()
def manager(tmp_path, toy_graph):
    key = SigningKey.generate()
    engine = InferenceEngine(toy_graph)
    slot = ActiveSlot(builtin_active(engine, None))
    acks = []
    m = BundleManager(slot, TrustedKeys([key.public]), Stats(), state_dir=tmp_path, tau=None, threads=0,
                      ack=lambda *a: acks.append(a), max_bytes=64 << 20)
    return m, key, acks, engine


def test_swap_accepts_persists_and_rejects(manager, tmp_path):
    m, key, acks, engine = manager
    fp = engine.info.fingerprint
    assert m.consider(make_bundle(key, 2, k=5, fingerprint=fp).pack())
    assert m.slot.active.version == 2 and len(m.slot.active.names) == 5 and acks[-1][0] is True
    assert (tmp_path / ACTIVE_FILE).exists()
    assert not m.consider(make_bundle(key, 2, fingerprint=fp).pack()) and acks[-1][4] == "not_newer"
    assert not m.consider(make_bundle(key, 3, fingerprint="0" * 64).pack()) and acks[-1][4] == "fingerprint_mismatch"
    huge = resign(make_bundle(key, 4, fingerprint=fp).files, key, {"axis_pos.npy": npy(np.full((8, 16), 3e38)),
                                                               "axis_neg.npy": npy(np.full((8, 16), -3e38))})
    assert not m.consider(pack(huge)) and acks[-1][4] == "smoke_failed"
    assert m.slot.active.version == 2
    # a fresh manager resumes the persisted bundle after verifying it again
    slot2 = ActiveSlot(builtin_active(engine, None))
    m2 = BundleManager(slot2, m.trusted, Stats(), state_dir=tmp_path, tau=None, threads=0, ack=lambda *a: None,
                       max_bytes=1 << 26)
    assert m2.resume().version == 2


def test_smoke_test_passes_the_builtin_head_and_refuses_broken_outputs(toy_graph, monkeypatch):
    active = builtin_active(InferenceEngine(toy_graph), 0.2)
    smoke_test(active)  # finite, consistent outputs of the graph's own head: no ValueError
    run = active.engine.run

    def nan_prob(images, head, tau):
        out = dict(run(images, head, tau))
        out["prob"] = np.full_like(out["prob"], np.nan)
        return out

    monkeypatch.setattr(active.engine, "run", nan_prob)
    with pytest.raises(ValueError, match="prob"):
        smoke_test(active)
