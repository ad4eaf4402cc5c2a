"""In-process pieces of the runtime: schema, config, intake, ROIs, forwarding, swaps."""

import json

import cv2
import numpy as np
import pytest

from a4d_edge import schema
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.runtime import config as C
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.runtime.forward import Dedup, TokenBucket
from a4d_edge.errors import InputRejected
from a4d_edge.runtime.intake import frame_from_sample
from a4d_edge.runtime.rois import RoiBoard, crop_boxes, parse_rois
from a4d_edge.runtime.status import Stats
from a4d_edge.runtime.swap import ActiveSlot, BundleManager, builtin_active, smoke_test
from a4d_edge.zenoh_config import ZenohSettings, build_config
from rt_helpers import TOY_GRAPH, encode, make_bundle, npy, resign, scene

LIMIT = 1 << 20


# ---------------------------------------------------------------- schema

def _aff_msg(**over):
    msg = {"schema": schema.AFFORDANCE, "robot": "r", "camera": "c", "seq": 1, "stamp_ns": 5, "source": "zenoh",
           "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": "ab", "names": ["x", "y"], "tau": 0.1,
           "task": None, "rois": "frame", "image_size": [4, 4],
           "crops": [{"box": [0, 0, 4, 4], "object_id": None, "prob": [0.1, 0.9], "label": [False, True],
                      "uncertain": [False, False]}],
           "timings_ms": {k: 0.1 for k in ("decode", "roi_wait", "preprocess", "inference", "total")}}
    msg.update(over)
    return msg


def test_schema_accepts_and_names_the_problem():
    schema.validate(schema.AFFORDANCE, _aff_msg())
    bad = _aff_msg()
    bad["crops"][0]["prob"] = [0.1, 1.5]
    with pytest.raises(schema.SchemaError, match=r"crops\[0\]\.prob\[1\]"):
        schema.validate(schema.AFFORDANCE, bad)
    bad = _aff_msg()
    bad["crops"][0]["label"] = [True]
    with pytest.raises(schema.SchemaError, match="1 entries for 2"):
        schema.validate(schema.AFFORDANCE, bad)
    with pytest.raises(schema.SchemaError, match="unexpected keys"):
        schema.validate(schema.AFFORDANCE, _aff_msg(extra=1))
    with pytest.raises(schema.SchemaError, match="missing"):
        schema.validate(schema.AFFORDANCE, {k: v for k, v in _aff_msg().items() if k != "seq"})
    with pytest.raises(schema.SchemaError):
        schema.validate(schema.AFFORDANCE, _aff_msg(tau=float("nan")))
    assert not schema.is_valid(schema.ROIS, {"seq": 1, "boxes": [[0, 0, 1]]})
    assert schema.is_valid(schema.ROIS, {"seq": 1, "boxes": [[0, 0, 1, 1]], "extra": "ok"})


# ---------------------------------------------------------------- config

def test_config_toml_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('robot = "a"\nmodel = "m.onnx"\n[[cameras]]\nname = "front"\ncrop = [0, 0, 10, 10]\n'
                 '[zenoh]\nlisten = ["tcp/127.0.0.1:1"]\n[limits]\nroi_wait_ms = 5\n')
    cfg = C.load(p, ['zenoh.connect=["tcp/127.0.0.1:7447"]', "tau=0.2", "robot=b", "limits.uncertain_rate=3",
                     'cameras=[{name="x"}, {name="y", crop=[1,1,5,5]}]', "output.include_embedding=true"])
    assert cfg.robot == "b" and cfg.tau == 0.2 and cfg.limits.roi_wait_ms == 5.0
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.model == str(tmp_path / "m.onnx")
    assert [c.name for c in cfg.cameras] == ["x", "y"] and cfg.cameras[1].crop == [1, 1, 5, 5]
    assert cfg.output.include_embedding is True and cfg.limits.uncertain_rate == 3.0
    with pytest.raises(ValueError, match="unknown keys"):
        C.load(p, ["limits.roi_wait=5"])
    with pytest.raises(ValueError, match="tau"):
        C.load(p, ["tau=0.7"])
    with pytest.raises(ValueError, match="expected an integer"):
        C.load(p, ["threads=two"])


def test_example_config_loads():
    cfg = C.load(TOY_GRAPH.parents[2] / "configs" / "runtime.example.toml")
    assert [c.name for c in cfg.cameras] == ["front", "wrist"] and not cfg.zenoh.multicast_scouting


def test_zenoh_config_keys():
    s = ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], multicast_scouting=False, gossip=False,
                      tls={"root_ca_certificate": "/x/ca.pem", "enable_mtls": True})
    conf = build_config(s)
    j = lambda k: json.loads(conf.get_json(k))  # noqa: E731
    assert j("mode") == "client" and j("connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert j("scouting/multicast/enabled") is False and j("scouting/gossip/enabled") is False
    assert j("transport/link/tls/root_ca_certificate") == "/x/ca.pem"
    assert j("transport/link/tls/enable_mtls") is True
    with pytest.raises(ValueError):
        ZenohSettings(mode="mesh")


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
    bad = []
    mode, boxes = crop_boxes(r, None, 100, 50, bad.append)
    assert mode == "detector" and [b for b, _, _ in boxes] == [[0, 0, 10, 10], [0, 0, 20, 50]] and len(bad) == 1
    assert crop_boxes(None, [10, 10, 40, 40], 100, 50, bad.append)[0] == "crop"
    assert crop_boxes(None, None, 100, 50, bad.append) == ("frame", [([0, 0, 100, 50], None, None)])
    for payload in (b"nope", b'{"seq": 1}', b'{"seq": 1, "boxes": [[1, 2, "x", 4]]}',
                    b'{"seq": 1, "boxes": [[0,0,1,1]], "object_ids": [1, 2]}'):
        with pytest.raises(InputRejected) as e:
            parse_rois(payload, LIMIT, 8)
        assert e.value.kind == "bad_rois"


# ---------------------------------------------------------------- forwarding primitives

def test_token_bucket_and_dedup():
    t = [0.0]
    clock = lambda: t[0]  # noqa: E731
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
def manager(tmp_path):
    key = SigningKey.generate()
    engine = InferenceEngine(TOY_GRAPH)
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
    assert (tmp_path / "active.a4db").exists()
    assert not m.consider(make_bundle(key, 2, fingerprint=fp).pack()) and acks[-1][4] == "not_newer"
    assert not m.consider(make_bundle(key, 3, fingerprint="0" * 64).pack()) and acks[-1][4] == "fingerprint_mismatch"
    huge = resign(make_bundle(key, 4, fingerprint=fp).files, key, {"axis_pos.npy": npy(np.full((8, 16), 3e38)),
                                                               "axis_neg.npy": npy(np.full((8, 16), -3e38))})
    assert not m.consider(B_pack(huge)) and acks[-1][4] == "smoke_failed"
    assert m.slot.active.version == 2
    # a fresh manager resumes the persisted bundle after verifying it again
    slot2 = ActiveSlot(builtin_active(engine, None))
    m2 = BundleManager(slot2, m.trusted, Stats(), state_dir=tmp_path, tau=None, threads=0, ack=lambda *a: None,
                       max_bytes=1 << 26)
    assert m2.resume().version == 2


def B_pack(files):
    from a4d_edge.bundle import pack

    return pack(files)


def test_smoke_test_on_builtin():
    smoke_test(builtin_active(InferenceEngine(TOY_GRAPH), 0.2))
