"""End to end through real Zenoh: a camera process at 30 Hz → `a4d-edge run` → a subscriber.

Every affordance message is checked against the schema and against the numpy
reference: prob/label/uncertain from ``method.predict`` on the message's own embedding,
and the embedding itself recomputed from the crop (decode → prepare → encoder) — with
onnx installed, by a numpy re-implementation of the toy encoder, independent of
onnxruntime.
"""


import numpy as np
import pytest

from a4d_edge import method, schema
from a4d_edge.contract import affordance_key
from a4d_edge.preprocess import decode_image, normalize, prepare
from a4d_edge.runtime.engine import InferenceEngine
from helpers.runtime import Collector, boxes_for, encode, free_port, run_helper, scene, status
from helpers.toy import TOY_GRAPH, toy_head
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
N_FRAMES = 90
AFFORDANCES = affordance_key("r1", "cam0")


def numpy_toy_encoder():
    """The toy encoder's weights read with onnx, applied in numpy; None without onnx."""
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        return None
    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(TOY_GRAPH).graph.initializer}
    w, b = inits["proj_w"], inits["proj_b"]

    def encode_np(prepared, cfg):
        x = normalize(prepared, cfg)  # [N, 3, S, S]
        n, c, s, _ = x.shape
        g = 4
        pooled = x.reshape(n, c, g, s // g, g, s // g).mean(axis=(3, 5))
        return method.l2_normalize(pooled.reshape(n, -1) @ w + b)
    return encode_np


def test_stream_matches_reference(start_runtime):
    port = free_port()
    axes, tables = toy_head()
    engine = InferenceEngine(TOY_GRAPH)
    cfg = engine.info.preprocess
    encode_np = numpy_toy_encoder()
    settings = {"output": {"include_embedding": True}, "limits": {"roi_wait_ms": 200}}
    with start_runtime(port, settings=settings) as (rt, session):
        col = Collector(session, "r1")
        pub = run_helper("camera_publisher", port, "r1", "cam0", N_FRAMES, 30, "png,jpeg,rgb8", capture_output=True,
                         timeout=60)
        assert pub.returncode == 0, pub.stderr
        sent = {int(line.split()[0]): line.split()[1] for line in pub.stdout.split("\n") if line.strip()}
        assert len(sent) == N_FRAMES

        def accounted() -> dict | None:
            """The status once every frame sent was received and either served (and its message seen) or
            replaced unread; on a busy machine more are replaced, none is lost."""
            st = status(session, "r1")
            cam = st["cameras"]["cam0"]
            done = cam["frames_received"] == N_FRAMES and cam["frames_in"] + cam["stale_skipped"] == N_FRAMES
            return st if done and cam["frames_out"] == len(col.of(AFFORDANCES)) else None

        st = wait_until(accounted, 60, f"all {N_FRAMES} frames received and served or replaced")
        msgs = col.json_of(AFFORDANCES)
    schema.validate(schema.STATUS, st)
    cam = st["cameras"]["cam0"]
    assert cam["frames_in"] == cam["frames_out"] == len(msgs), st
    assert cam["frames_received"] == N_FRAMES and cam["frames_in"] + cam["stale_skipped"] == N_FRAMES, st
    assert st["errors"] == {}, st
    assert len(msgs) >= N_FRAMES // 2  # some may be replaced unseen (newest-only, more on a busy machine), never queued
    # The publisher sends each frame's ROIs before the frame, and the worker takes ROIs and
    # frames from one inbox in arrival order: every frame, the first one too, has its ROIs.
    modes = [m["rois"] for m in msgs]
    assert all(mode == "detector" for mode in modes), modes
    n_crops = 0
    for msg in msgs:
        schema.validate(schema.AFFORDANCE, msg)
        seq = msg["seq"]
        assert msg["bundle"]["kind"] == "builtin" and msg["names"] == list(axes.names)
        assert msg["rois"] == "detector" and msg["task"] == "tidy the table"
        fmt = sent[seq]
        img = scene(seq) if fmt == "rgb8" else decode_image(encode(scene(seq), fmt))
        assert [c["box"] for c in msg["crops"]] == boxes_for(seq)
        prepared = np.stack([prepare(img, cfg, c["box"]) for c in msg["crops"]])
        emb = np.array([c["embedding"] for c in msg["crops"]], np.float32)
        np.testing.assert_allclose(emb, engine.run(prepared)["embedding"], atol=1e-6)
        if encode_np is not None:
            np.testing.assert_allclose(emb, encode_np(prepared, cfg), atol=1e-4)
        ref = method.predict(emb, axes, tables, msg["tau"])
        prob = np.array([c["prob"] for c in msg["crops"]], np.float32)
        np.testing.assert_allclose(prob, ref.prob, atol=1e-5)
        clear = np.abs(ref.lam - 0.5) > 1e-4
        assert (np.array([c["label"] for c in msg["crops"]])[clear] == ref.label[clear]).all()
        np.testing.assert_array_equal(np.array([c["uncertain"] for c in msg["crops"]]),
                                      method.uncertain(prob, msg["tau"]))
        t = msg["timings_ms"]
        assert t["total"] >= t["inference"] and t["total"] < 1000
        n_crops += len(msg["crops"])
    assert n_crops > len(msgs)  # several ROIs per frame went through one batched run
