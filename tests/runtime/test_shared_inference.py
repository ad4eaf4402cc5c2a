"""``inference = "shared"`` (one inference thread batching every camera) and ``decode_reduced``.

Real runtimes on loopback Zenoh, the toy graph; every answer is checked against the same
frame run through the engine in this process, so a row given to the wrong camera, a
message mixing two bundle versions, or a reduced decode that changes decisions fails.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from a4d_edge import contract, method
from a4d_edge.config import from_dict
from a4d_edge.preprocess import prepare
from a4d_edge.runtime.active import ActiveSlot, builtin_active
from a4d_edge.runtime.config import RuntimeConfig
from a4d_edge.runtime.engine import Head, InferenceEngine
from a4d_edge.runtime.infer import SharedInference
from a4d_edge.runtime.intake import frame_from_sample
from a4d_edge.runtime.node import RuntimeNode
from a4d_edge.runtime.rois import crop_boxes, reduced_scale
from helpers.runtime import (
    BLOCK,
    Collector,
    boxes_for,
    client_session,
    encode,
    free_port,
    make_bundle,
    put_frame,
    runtime_config,
    scene,
    status,
    wait_for_subscribers,
)
from helpers.toy import TOY_GRAPH
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
CAMS = ("cam0", "cam1")
SEQ0 = {"cam0": 0, "cam1": 100}  # different seqs → different scenes and boxes per camera


@pytest.fixture(scope="module")
def engine() -> InferenceEngine:
    return InferenceEngine(TOY_GRAPH)


def _reference(engine: InferenceEngine, img: np.ndarray, boxes: list[list[int]], head: Head | None = None,
               tau: float | None = None) -> dict[str, np.ndarray]:
    """The frame's crops run alone through the engine in this process (what the runtime should answer)."""
    h, w = img.shape[:2]
    _, kept = crop_boxes(None if not boxes else _roiset(boxes), None, w, h, lambda k, d: None, 8)
    batch = np.stack([prepare(img, engine.info.preprocess, b) for b, _, _ in kept])
    return engine.run(batch, head, tau)


def _roiset(boxes: list[list[int]]) -> Any:
    from a4d_edge.runtime.rois import RoiSet

    return RoiSet(seq=0, boxes=boxes, object_ids=[None] * len(boxes), labels=[None] * len(boxes), task=None)


def _check_against(msg: dict[str, Any], ref: dict[str, np.ndarray], tau: float) -> None:
    probs = np.array([c["prob"] for c in msg["crops"]])
    np.testing.assert_allclose(probs, ref["prob"], atol=1e-4)
    assert [c["state"] for c in msg["crops"]] == method.state(ref["prob"], tau).tolist()


# ---------------------------------------------------------------- the inference thread alone

def test_one_batch_serves_every_camera_its_own_rows(engine):
    """Three cameras queued before the thread starts: one engine run, each camera its own rows."""
    slot = ActiveSlot(builtin_active(engine, None))
    shared = SharedInference(slot)
    pcfg = engine.info.preprocess
    batches = {f"c{i}": np.stack([prepare(scene(10 * i + j), pcfg) for j in range(i + 1)]) for i in range(3)}
    results: dict[str, Any] = {}

    def submit(cam: str) -> None:
        results[cam] = shared.run(cam, batches[cam], pcfg)

    threads = [threading.Thread(target=submit, args=(c,), daemon=True) for c in batches]
    for t in threads:
        t.start()
    wait_until(lambda: len(shared._pending) == 3, 10, "three queued requests")
    with pytest.raises(RuntimeError, match="already has a frame"):
        shared.run("c0", batches["c0"], pcfg)  # a camera never has two requests queued
    old = slot.active
    shared.start()
    try:
        for t in threads:
            t.join(10)
        assert shared.batches == 1 and shared.frames == 3
        for cam, res in results.items():
            assert res.batch_cameras == 3 and res.active is old
            ref = engine.run(batches[cam])
            assert res.outputs["prob"].shape == ref["prob"].shape
            np.testing.assert_allclose(res.outputs["prob"], ref["prob"], atol=1e-5)
        # a hot-swap waits until every camera of the batch has released (published) its rows
        new = builtin_active(engine, 0.2)
        done: list[bool] = []
        swapper = threading.Thread(target=lambda: done.append(slot.install(new, timeout_s=20)), daemon=True)
        swapper.start()
        wait_until(lambda: slot.active is new, 10, "the new active installed")
        assert any(b is old for b in slot._busy.values())  # the batch still holds the old bundle
        for res in results.values():
            res.release()
            res.release()  # idempotent
        swapper.join(10)
        assert done == [True] and not slot._busy
        res = shared.run("c0", batches["c0"], pcfg)
        assert res.active is new
        res.release()
    finally:
        shared.close()


def test_reduced_scale_rule():
    assert reduced_scale([], 32) == 1
    assert reduced_scale([[0, 0, 300, 256]], 32) == 8
    assert reduced_scale([[0, 0, 300, 255]], 32) == 4
    assert reduced_scale([[0, 0, 300, 256], [10, 10, 74, 200]], 32) == 2  # the smallest box decides
    assert reduced_scale([[0, 0, 63, 300]], 32) == 1


def test_intake_decodes_a_jpeg_at_the_chosen_scale():
    img = cv2.resize(scene(4), (642, 481), interpolation=cv2.INTER_NEAREST)
    jpeg = encode(img, "jpeg")
    asked: list[tuple[Any, int, int]] = []

    def choose(seq: int | None, w: int, h: int) -> int:
        asked.append((seq, w, h))
        return 4

    f = frame_from_sample("c", jpeg, "image/jpeg", json.dumps({"seq": 9}).encode(), 1 << 22, choose_scale=choose)
    assert asked == [(9, 642, 481)]  # asked before decoding, with the header's size and the seq
    assert f.scale == 4 and f.image.shape == (121, 161, 3)  # libjpeg rounds each side up
    assert (f.width, f.height) == (642, 481)  # messages and boxes keep the frame's own size
    assert f.in_image([40, 8, 400, 480]) == [10.0, 2.0, 100.0, 120.0]
    png = frame_from_sample("c", encode(img, "png"), "image/png", None, 1 << 22, choose_scale=choose)
    assert png.scale == 1 and png.image.shape == img.shape  # only JPEG decodes reduced
    # an EXIF orientation tag (6: rotate 90°) turns neither decode: boxes stay in the header's grid
    tiff = b"MM\x00*\x00\x00\x00\x08" + b"\x00\x01" + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x06\x00\x00" + b"\x00" * 4
    app1 = b"Exif\x00\x00" + tiff
    rotated = jpeg[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpeg[2:]
    assert cv2.imdecode(np.frombuffer(rotated, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (642, 481)  # OpenCV would
    for scale, shape in ((1, (481, 642, 3)), (4, (121, 161, 3))):
        f = frame_from_sample("c", rotated, "image/jpeg", None, 1 << 22, choose_scale=lambda s, w, h, k=scale: k)
        assert f.scale == scale and f.image.shape == shape


# ---------------------------------------------------------------- two cameras through a runtime process

def _stream(session: Any, cams: tuple[str, ...], n: int, hz: float, stop: threading.Event,
            sent: dict[str, list[int]]) -> list[threading.Thread]:
    def camera(cam: str) -> None:
        t0 = time.monotonic()
        for i in range(n):
            if stop.is_set() or time.monotonic() - t0 > 60:
                return
            seq = SEQ0[cam] + i
            put_frame(session, "r1", cam, seq, fmt="png")
            sent[cam].append(seq)
            time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))

    threads = [threading.Thread(target=camera, args=(c,), daemon=True) for c in cams]
    for t in threads:
        t.start()
    return threads


@pytest.mark.parametrize("mode", ["shared", "per_camera"])
def test_two_cameras_each_get_their_own_answers(start_runtime, engine, mode):
    port = free_port()
    with start_runtime(port, cameras=CAMS, settings={"inference": mode}) as (rt, session):
        wait_for_subscribers(session, [contract.image_key("r1", "cam1"), contract.rois_key("r1", "cam1")])
        col = Collector(session, "r1", CAMS)
        sent: dict[str, list[int]] = {c: [] for c in CAMS}
        stop = threading.Event()
        threads = _stream(session, CAMS, 25, 20.0, stop, sent)
        for t in threads:
            t.join(60)
        keys = {c: contract.affordance_key("r1", c) for c in CAMS}

        def idle() -> bool:
            st = status(session, "r1")["cameras"]
            return all(st[c]["frames_received"] == len(sent[c]) and st[c]["frames_received"] ==
                       st[c]["frames_out"] + sum(st[c]["frame_errors"].values()) + st[c]["stale_skipped"]
                       for c in CAMS)

        wait_until(idle, 20, "both cameras idle")
        st = status(session, "r1")
        msgs = {c: col.json_of(keys[c]) for c in CAMS}
    assert st["errors"] == {}, st
    tau = float(st["active"]["tau"])
    for cam in CAMS:
        cs = st["cameras"][cam]
        assert cs["frames_in"] == cs["frames_out"] == len(msgs[cam]) > 5, (cam, cs)
        seqs = [m["seq"] for m in msgs[cam]]
        assert seqs == sorted(seqs) and set(seqs) <= set(sent[cam])  # its own frames, in order
        for m in msgs[cam]:
            assert m["camera"] == cam
            seq = m["seq"]
            boxes = boxes_for(seq)
            assert [c["box"] for c in m["crops"]] == [list(b) for b in boxes]
            _check_against(m, _reference(engine, scene(seq), boxes), tau)


def test_hot_swaps_under_two_shared_cameras_never_mix_versions(peer, start_runtime, engine):
    port = free_port()
    ks: dict[int, Any] = {}
    with start_runtime(port, keys=[peer.pub], cameras=CAMS, settings={"inference": "shared"}) as (rt, session):
        wait_for_subscribers(session, [contract.image_key("r1", "cam1"), contract.rois_key("r1", "cam1")])
        col = Collector(session, "r1", CAMS)
        sent: dict[str, list[int]] = {c: [] for c in CAMS}
        stop = threading.Event()
        threads = _stream(session, CAMS, 100000, 30.0, stop, sent)
        acks = contract.ack_key("r1")
        try:
            assert col.wait(lambda: all(len(col.of(contract.affordance_key("r1", c))) > 3 for c in CAMS), 15)
            pub = session.declare_publisher(contract.bundle_key("peer1", "base"))
            for i, k in enumerate((5, 3, 8, 4)):
                version = 2 + i
                b = make_bundle(peer.key, version, k=k, seed=i)
                ks[version] = b
                pub.put(b.pack())
                assert col.wait(lambda v=version: any(a["version"] == v for a in col.json_of(acks)), 15), rt.log()
                # both streams served under the new version before the next swap
                assert col.wait(lambda v=version: all(
                    sum(m["bundle"]["version"] == v for m in col.json_of(contract.affordance_key("r1", c))) >= 6
                    for c in CAMS), 20), rt.log()
        finally:
            stop.set()
            for t in threads:
                t.join(10)

        def drained() -> dict | None:
            st = status(session, "r1")
            cams = st["cameras"]
            done = all(cams[c]["frames_received"] == len(sent[c]) and cams[c]["frames_in"] == cams[c]["frames_out"]
                       == len(col.of(contract.affordance_key("r1", c))) for c in CAMS)
            return st if done else None

        st = wait_until(drained, 20, "both streams served and received")
        items = list(col.items)
    assert st["errors"] == {} and st["swaps"]["accepted"] == 4, st
    current = {c: 1 for c in CAMS}  # the newest acked version, per camera stream
    checked = 0
    affordance_keys = {contract.affordance_key("r1", c): c for c in CAMS}
    for key, payload, _ in items:
        if key == contract.ack_key("r1"):
            ack = json.loads(payload)
            assert ack["accepted"]
            current = dict.fromkeys(CAMS, ack["version"])
            continue
        if key not in affordance_keys:  # uncertain crops
            continue
        data = json.loads(payload)
        cam = data["camera"]
        assert cam == affordance_keys[key]
        v = data["bundle"]["version"]
        assert v in (current[cam], current[cam] + 1), (cam, v, current[cam])  # never older than the last ack
        seq = data["seq"]
        if v == 1:
            ref = _reference(engine, scene(seq), boxes_for(seq), None, data["tau"])
        else:
            b = ks[v]
            assert data["names"] == list(b.names) and data["bundle"]["id"] == b.bundle_id
            ref = _reference(engine, scene(seq), boxes_for(seq), Head(b.axes, b.tables, b.version, b.bundle_id),
                             data["tau"])
        _check_against(data, ref, data["tau"])  # the outputs are those of the version the message names
        checked += 1
    assert checked > 40


# ---------------------------------------------------------------- reduced decode, in process on real Zenoh

def _big(seq: int) -> np.ndarray:
    """A 640x480 frame: a test scene scaled up (blocks stay sharp), so large ROIs are realistic."""
    return cv2.resize(scene(seq), (640, 480), interpolation=cv2.INTER_NEAREST)


def _area_graph(tmp_path: Path) -> Path:
    """The toy graph whose metadata says its crops are resized with ``area`` (an antialiasing resize)."""
    onnx = pytest.importorskip("onnx")  # the lean environment cannot edit graphs
    model = onnx.load(str(TOY_GRAPH))
    for p in model.metadata_props:
        if p.key == contract.META_PREPROCESS:
            cfg = json.loads(p.value)
            cfg["interpolation"] = "area"
            p.value = json.dumps(cfg)
    path = tmp_path / "toy_area.onnx"
    onnx.save(model, str(path))
    return path


def test_reduced_decode_never_with_a_sampling_resize(tmp_path: Path, engine):
    """The toy graph resizes bilinearly: a reduced decode would change its pixels, so it is never used."""
    port = free_port()
    cfg: RuntimeConfig = from_dict(RuntimeConfig, runtime_config(tmp_path, port, settings={"decode_reduced": True}))
    node = RuntimeNode(cfg)
    node.start()
    session = client_session(port)
    try:
        wait_for_subscribers(session, [contract.image_key("r1", "cam0")])
        col = Collector(session, "r1")
        session.put(contract.image_key("r1", "cam0"), encode(_big(0), "jpeg"), encoding=zenoh.Encoding.IMAGE_JPEG,
                    attachment=json.dumps({"seq": 0}).encode(), congestion_control=BLOCK)
        assert col.wait(lambda: len(col.of(contract.affordance_key("r1", "cam0"))) == 1, 15)
        assert node.decode_scales["cam0"] == {1: 1}  # the whole 640x480 frame would allow 1/8
    finally:
        session.close()
        node.close()


def test_reduced_decode_only_where_the_rois_allow(tmp_path: Path):
    port = free_port()
    graph = _area_graph(tmp_path)
    engine = InferenceEngine(graph)
    cfg: RuntimeConfig = from_dict(RuntimeConfig, runtime_config(
        tmp_path, port, cameras=CAMS, settings={"model": str(graph), "decode_reduced": True,
                                                "limits": {"roi_wait_ms": 2000.0}}))
    node = RuntimeNode(cfg)
    node.start()
    session = client_session(port)
    try:
        wait_for_subscribers(session, [contract.image_key("r1", c) for c in CAMS] +
                             [contract.rois_key("r1", "cam0")])
        col = Collector(session, "r1", CAMS)
        key0, key1 = contract.affordance_key("r1", "cam0"), contract.affordance_key("r1", "cam1")
        scales = node.decode_scales

        def send(cam: str, seq: int, boxes: list[list[int]] | None, rois_first: bool = True) -> dict[str, Any]:
            img = _big(seq)
            n = len(col.of(contract.affordance_key("r1", cam)))
            roi = json.dumps({"seq": seq, "boxes": boxes}).encode() if boxes else None
            if roi is not None and rois_first:
                session.put(contract.rois_key("r1", cam), roi, congestion_control=BLOCK)
            session.put(contract.image_key("r1", cam), encode(img, "jpeg"), encoding=zenoh.Encoding.IMAGE_JPEG,
                        attachment=json.dumps({"seq": seq}).encode(), congestion_control=BLOCK)
            if roi is not None and not rois_first:
                time.sleep(0.05)
                session.put(contract.rois_key("r1", cam), roi, congestion_control=BLOCK)
            assert col.wait(lambda: len(col.of(contract.affordance_key("r1", cam))) > n, 15)
            msg: dict[str, Any] = col.json_of(contract.affordance_key("r1", cam))[-1]
            assert msg["seq"] == seq and msg["image_size"] == [640, 480]
            return msg

        large = [[0, 0, 300, 280], [320, 100, 640, 480]]  # short sides 280, 320 ≥ 8 × 32
        medium = [[10, 10, 200, 150], [300, 200, 600, 460]]  # 140 ≥ 4 × 32
        small = [[0, 0, 300, 280], [400, 400, 460, 470]]  # 60 < 2 × 32: the small box forces a full decode
        tau = float(node.slot.active.tau)
        for i, (boxes, scale) in enumerate(((large, 8), (medium, 4), (small, 1))):
            before = dict(scales.get("cam0", {}))
            msg = send("cam0", i, boxes)
            assert scales["cam0"].get(scale, 0) == before.get(scale, 0) + 1, (scale, scales)
            assert [c["box"] for c in msg["crops"]] == boxes  # boxes stay in the frame's coordinates
            if scale == 1:  # a full decode answers exactly as before
                full = frame_from_sample("c", encode(_big(i), "jpeg"), "image/jpeg", None, 1 << 22).image
                _check_decisions(msg, _reference(engine, full, boxes), tau)
            # Reduced decodes are NOT checked for equal decisions: they flip some (2 of 8 on the
            # first crop here; 2-6 % on the default model, docs/performance.md "Decode"), which is
            # why decode_reduced is off by default.
        # the ROIs come after their frame: unknown at decode time, so the frame is decoded whole
        before1 = scales["cam0"].get(1, 0)
        send("cam0", 3, large, rois_first=False)
        assert scales["cam0"][1] == before1 + 1
        # no detector on cam1: the whole frame is the box (480 px ≥ 8 × 32)
        msg = send("cam1", 0, None)
        assert scales["cam1"] == {8: 1} and msg["rois"] == "frame" and msg["crops"][0]["box"] == [0, 0, 640, 480]
        assert len(col.of(key0)) == 4 and len(col.of(key1)) == 1
        assert node.stats.snapshot()["errors"] == {}
    finally:
        session.close()
        node.close()


def _check_decisions(msg: dict[str, Any], ref: dict[str, np.ndarray], tau: float) -> None:
    """Same ``state`` for every affordance of every crop (probabilities may move a little)."""
    assert [c["state"] for c in msg["crops"]] == method.state(ref["prob"], tau).tolist()
