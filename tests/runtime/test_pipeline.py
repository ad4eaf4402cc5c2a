"""The frame path's seams: a sink added through the public protocol, one sink's failure isolated,
the crop plan, a folder of images as a frame source of a real runtime process, and a source
kind registered without editing the runtime.

Real Zenoh on loopback (explicit ports, no multicast scouting), the toy graph on onnxruntime,
bounded waits on conditions.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from a4d_edge import contract, schema
from a4d_edge.config import from_dict
from a4d_edge.runtime.config import RuntimeConfig
from a4d_edge.runtime.node import RuntimeNode
from a4d_edge.runtime.pipeline import CropPlan, FrameSink, ServedFrame, plan_crops
from a4d_edge.runtime.rois import RoiSet
from helpers.runtime import (
    BLOCK,
    Collector,
    client_session,
    encode,
    free_port,
    put_frame,
    runtime_config,
    scene,
    status,
    wait_for_subscribers,
)

pytestmark = pytest.mark.lean
N = 6


class ToySink:
    """A sink written against the protocol alone: it keeps what it is handed."""

    name = "toy"

    def __init__(self) -> None:
        self.served: list[ServedFrame] = []
        self.boxes: list[list[list[int]]] = []
        self._cond = threading.Condition()

    def serve(self, served: ServedFrame) -> None:
        with self._cond:
            self.served.append(served)
            self.boxes.append([list(b) for b, _, _ in served.crops])  # buffers are reused: copy what is kept
            self._cond.notify_all()

    def wait(self, n: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.served) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


class BrokenSink:
    name = "broken"

    def __init__(self) -> None:
        self.calls = 0

    def serve(self, served: ServedFrame) -> None:
        self.calls += 1
        raise RuntimeError("this sink always fails")


def _node(tmp_path: Path, port: int, **settings: Any) -> RuntimeNode:
    cfg: RuntimeConfig = from_dict(RuntimeConfig, runtime_config(tmp_path, port, settings={
        "limits": {"roi_wait_ms": 2000.0}, **settings}))
    return RuntimeNode(cfg)


def test_a_sink_added_through_the_protocol_gets_every_served_frame(tmp_path: Path):
    port = free_port()
    node = _node(tmp_path, port)
    toy = ToySink()
    sink: FrameSink = toy  # the protocol is all a sink needs
    node.add_sink(sink)
    node.start()
    session = client_session(port)
    try:
        wait_for_subscribers(session, [contract.image_key("r1", "cam0"), contract.rois_key("r1", "cam0")])
        col = Collector(session, "r1")
        key = contract.affordance_key("r1", "cam0")
        for seq in range(N):
            put_frame(session, "r1", "cam0", seq, fmt="png" if seq % 2 else "jpeg")
            assert col.wait(lambda seq=seq: len(col.of(key)) == seq + 1, 15), node.stats.snapshot()
        assert toy.wait(N, 15)
        msgs = col.json_of(key)
        assert [s.seq for s in toy.served] == [m["seq"] for m in msgs] == list(range(N))
        for served, boxes, msg in zip(toy.served, toy.boxes, msgs, strict=True):
            assert served.camera == "cam0" and served.rois is not None and served.rois.seq == served.seq
            assert json.loads(json.dumps(served.message)) == msg  # the message the sink saw is the one sent
            assert boxes == [c["box"] for c in msg["crops"]] and served.plan.mode == msg["rois"] == "detector"
            assert served.outputs is not None and served.outputs["prob"].shape[0] == len(msg["crops"])
            assert served.active.names == tuple(msg["names"]) and served.task == msg["task"] == "tidy the table"
            assert dict(served.timings_ms) == msg["timings_ms"]
            assert msg["timings_ms"]["total"] >= msg["timings_ms"]["inference"]
        assert node.stats.snapshot()["errors"] == {}
    finally:
        session.close()
        node.close()


def test_a_failing_sink_is_counted_and_the_other_outputs_still_get_the_frame(tmp_path: Path):
    port = free_port()
    node = _node(tmp_path, port)
    broken, toy = BrokenSink(), ToySink()
    node.add_sink(broken)
    node.add_sink(toy)
    node.start()
    session = client_session(port)
    try:
        wait_for_subscribers(session, [contract.image_key("r1", "cam0"), contract.rois_key("r1", "cam0")])
        col = Collector(session, "r1")
        key = contract.affordance_key("r1", "cam0")
        for seq in range(N):
            put_frame(session, "r1", "cam0", seq)
            assert col.wait(lambda seq=seq: len(col.of(key)) == seq + 1, 15), node.stats.snapshot()
        assert toy.wait(N, 15) and broken.calls == N
        st = status(session, "r1")
        assert st["errors"] == {"output_failed": N}, st["errors"]
        cam = st["cameras"]["cam0"]
        assert cam["frames_out"] == N and cam["frame_errors"] == {}, cam
        schema.validate(schema.STATUS, st)
    finally:
        session.close()
        node.close()


def test_the_crop_plan_counts_refused_boxes_and_picks_the_decode_scale():
    from a4d_edge.bounded_decode import NOT_DECODED
    from a4d_edge.preprocess import PreprocessCfg

    rois = RoiSet(seq=3, boxes=[[0, 0, 300, 280], [10, 10, 12, 400], [700, 0, 800, 10]], object_ids=[1, 2, 3],
                  labels=["cup", None, None], task=None)
    plan = plan_crops(rois, None, 640, 480, min_side=8)
    assert isinstance(plan, CropPlan) and plan.mode == "detector"
    assert plan.crops == [([0, 0, 300, 280], 1, "cup")]
    assert sorted(k for k, _ in plan.refused) == ["bad_roi_box", "roi_too_small"]
    assert plan.fits(rois, 640, 480) and not plan.fits(rois, 320, 240) and not plan.fits(None, 640, 480)
    bilinear, area = PreprocessCfg(size=32), PreprocessCfg(size=32, interpolation="area")
    assert plan.decode_scale(bilinear, decode_reduced=True) == 1  # a sampling resize needs the full pixels
    assert plan.decode_scale(area, decode_reduced=False) == 1
    assert plan.decode_scale(area, decode_reduced=True) == 8  # 280 px ≥ 8 × 32
    nothing = plan_crops(RoiSet(seq=4, boxes=[[0, 0, 3, 3]], object_ids=[None], labels=[None], task=None),
                         None, 640, 480, min_side=8)
    assert nothing.crops == [] and nothing.decode_scale(area, decode_reduced=True) == NOT_DECODED
    whole = plan_crops(None, None, 640, 480, min_side=8)
    assert whole.mode == "frame" and whole.crops == [([0, 0, 640, 480], None, None)] and whole.refused == []
    fixed = plan_crops(None, [10, 20, 110, 120], 640, 480, min_side=8)
    assert fixed.mode == "crop" and fixed.crops == [([10, 20, 110, 120], None, None)]


def test_a_folder_of_images_feeds_a_runtime_process(tmp_path: Path, start_runtime):
    folder = tmp_path / "shelf"
    folder.mkdir()
    port = free_port()
    settings = {"sources": [{"kind": "folder", "path": str(folder), "camera": "shelf", "poll_s": 0.05}]}
    images = [scene(i, w=160 + 16 * i, h=120 + 8 * i) for i in range(N)]
    with start_runtime(port, settings=settings) as (rt, session):
        col = Collector(session, "r1", ("cam0", "shelf"))
        status(session, "r1")  # a reply after our subscriber reached the runtime
        key = contract.affordance_key("r1", "shelf")
        for i, img in enumerate(images):
            fmt = "png" if i % 2 else "jpeg"
            hidden = folder / f".{i:03d}.{fmt}"  # written under a dot name, then renamed: never read half-written
            hidden.write_bytes(encode(img, fmt))
            hidden.rename(folder / f"{i:03d}.{'png' if fmt == 'png' else 'jpg'}")
        (folder / "notes.txt").write_text("not an image")
        assert col.wait(lambda: len(col.of(key)) >= N, 30), rt.log()
        msgs = col.json_of(key)
        assert len(msgs) == N
        for i, msg in enumerate(msgs):
            schema.validate(schema.AFFORDANCE, msg)
            assert msg["camera"] == "shelf" and msg["seq"] == i  # name order; the camera counts the frames
            assert msg["image_size"] == [images[i].shape[1], images[i].shape[0]]
            assert msg["rois"] == "frame" and len(msg["crops"]) == 1
            crop = msg["crops"][0]
            assert crop["box"] == [0, 0, *msg["image_size"]]
            assert len(crop["prob"]) == len(msg["names"]) and all(0.0 <= p <= 1.0 for p in crop["prob"])
        st = status(session, "r1")
        shelf = st["cameras"]["shelf"]
        assert shelf["frames_received"] == shelf["frames_out"] == N, shelf
        assert shelf["stale_skipped"] == 0 and shelf["frame_errors"] == {}, shelf
        # a frame on the camera's Zenoh key is still served beside the folder's
        session.put(contract.image_key("r1", "cam0"), encode(scene(0), "png"), encoding=zenoh.Encoding.IMAGE_PNG,
                    congestion_control=BLOCK)
        assert col.wait(lambda: len(col.of(contract.affordance_key("r1", "cam0"))) == 1, 15), rt.log()


def test_a_folder_that_is_not_a_directory_stops_the_start(tmp_path: Path):
    port = free_port()
    node = _node(tmp_path, port, sources=[{"kind": "folder", "path": str(tmp_path / "missing"), "camera": "c"}])
    try:
        with pytest.raises(Exception, match="is not a directory"):
            node.start()
    finally:
        node.close()


def test_an_unknown_source_kind_is_a_config_error(tmp_path: Path):
    from a4d_edge.errors import ConfigError

    with pytest.raises(ConfigError, match="kind 'mcap'"):
        from_dict(RuntimeConfig, runtime_config(tmp_path, 1, settings={
            "sources": [{"kind": "mcap", "path": "x", "camera": "c"}]}))


class _ArrayFrame:
    """An encoded frame of a toy transport: the pixels themselves."""

    def __init__(self, camera: str, image: Any, seq: int):
        self.camera, self.image, self.seq = camera, image, seq

    def decode(self, choose_scale: Any = None) -> Any:
        from a4d_edge.runtime.intake import Frame

        return Frame(camera=self.camera, seq=self.seq, stamp_ns=time.time_ns(), image=self.image, encoding="rgb8",
                     received_ns=time.time_ns(), decode_ms=0.0)


class ToySource:
    """A transport written against the FrameSource protocol alone: frames handed to it by the test."""

    def __init__(self, camera: str):
        self.camera = camera
        self.inbox: Any = None
        self.closed = False

    def start(self, inbox: Any) -> None:
        self.inbox = inbox

    def close(self) -> None:
        self.closed = True

    def send(self, image: Any, seq: int) -> None:
        assert self.inbox.wait_slot_free(10)
        self.inbox.put_frame(_ArrayFrame(self.camera, image, seq))


def test_a_registered_source_kind_feeds_its_camera(tmp_path: Path):
    from a4d_edge.runtime.pipeline import FrameSource, register_source
    from a4d_edge.runtime.pipeline.sources import SOURCE_KINDS

    made: list[ToySource] = []

    def factory(spec: Any, ctx: Any) -> FrameSource:
        made.append(ToySource(spec.camera))
        return made[-1]

    register_source("toy", factory)
    try:
        port = free_port()
        node = _node(tmp_path, port, sources=[{"kind": "toy", "camera": "arm"}])
        node.start()
        session = client_session(port)
        try:
            col = Collector(session, "r1", ("cam0", "arm"))
            status(session, "r1")  # a reply after our subscriber reached the runtime
            (src,) = made
            key = contract.affordance_key("r1", "arm")
            for seq in range(N):
                src.send(scene(seq), seq)
            assert col.wait(lambda: len(col.of(key)) == N, 15), node.stats.snapshot()
            msgs = col.json_of(key)
            assert [m["seq"] for m in msgs] == list(range(N))
            assert all(m["image_size"] == [160, 120] and m["rois"] == "frame" for m in msgs)
            assert node.stats.snapshot()["cameras"]["arm"]["frames_out"] == N
        finally:
            session.close()
            node.close()
        assert src.closed
    finally:
        SOURCE_KINDS.pop("toy", None)
