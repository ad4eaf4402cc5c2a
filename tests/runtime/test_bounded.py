"""Bounded work per input and decoding what was declared (docs/runtime.md, "Bounded work").

The four amplification inputs of the fault campaign (``a4d-edge bench faults``) are refused
from their headers under their own kinds, ``prepare`` never builds an intermediate over its
bound, only the declared format is decoded, and decoder warnings refuse a corrupt JPEG
without reaching raw stderr. Timings and memory are the benchmark's; these are the facts.
"""

import json
import time

import cv2
import numpy as np
import pytest
import zenoh

from a4d_edge.contract import affordance_key, image_key, rois_key
from a4d_edge.errors import InputRejected
from a4d_edge.preprocess import (
    _INTERPOLATION,
    MAX_INTERMEDIATE,
    PreprocessCfg,
    decode_image,
    intermediate_pixels,
    prepare,
    read_header,
)
from a4d_edge.reliability.inputs import amplification_inputs, jpeg, png_of_zeros, scene
from a4d_edge.runtime.intake import FrameLimits, frame_from_sample
from a4d_edge.runtime.rois import crop_boxes, parse_rois
from helpers.runtime import BLOCK, Collector, free_port, put_frame, run_json_script, status

pytestmark = pytest.mark.lean
LIMITS = FrameLimits()
AFFORDANCES = affordance_key("r1", "cam0")


def _old_prepare(image: np.ndarray, cfg: PreprocessCfg) -> np.ndarray:
    """prepare() without the bound: the pixels every accepted crop must still get."""
    h, w = image.shape[:2]
    s = int(cfg.size)
    scale = s / min(h, w)
    nw, nh = max(s, round(w * scale)), max(s, round(h * scale))
    resized = cv2.resize(image, (nw, nh), interpolation=_INTERPOLATION[cfg.interpolation])
    top, left = (nh - s) // 2, (nw - s) // 2
    return np.ascontiguousarray(resized[top:top + s, left:left + s])


def test_prepare_intermediate_is_bounded_and_pixels_unchanged():
    cfg = PreprocessCfg(size=96, interpolation="bicubic", resize_mode="shortest")
    bound = MAX_INTERMEDIATE * cfg.size ** 2
    rng = np.random.default_rng(0)
    accepted = refused = 0
    for h, w in [(2, 65500), (8, 4096), (30, 900), (32, 1024), (33, 1024), (96, 96), (480, 640), (2160, 64),
                 (9, 4096), (100, 3300), (3, 97), (4096, 130)]:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        try:
            out = prepare(img, cfg)
        except InputRejected as e:
            assert e.kind == "crop_too_elongated", e
            assert intermediate_pixels(w, h, cfg) > bound
            refused += 1
            continue
        assert intermediate_pixels(w, h, cfg) <= bound, (h, w)
        np.testing.assert_array_equal(out, _old_prepare(img, cfg))
        accepted += 1
    assert accepted >= 6 and refused >= 4
    # the other resize modes never build more than one model input
    for mode in ("squash", "longest"):
        c = PreprocessCfg(size=96, resize_mode=mode)
        assert intermediate_pixels(65500, 2, c) == 96 * 96
        assert prepare(np.zeros((2, 4000, 3), np.uint8), c).shape == (96, 96, 3)


def test_amplification_inputs_are_refused_from_their_headers():
    cases = [  # the campaign's inputs; the 16384² PNG with its header and a few rows only (same header)
        (jpeg(np.zeros((2, 65500, 3), np.uint8)), "image/jpeg", None, "bad_aspect_ratio"),
        (png_of_zeros(16384, 16384, rows=256), "image/png", None, "too_many_pixels"),
        (bytes(65536 * 2 * 3), "image/x-raw;rgb8", {"encoding": "rgb8", "width": 65536, "height": 2},
         "bad_aspect_ratio"),
        (png_of_zeros(9000, 1000, rows=4), "image/png", None, "side_too_long"),
    ]
    assert (read_header(cases[1][0]).width, read_header(cases[1][0]).height) == (16384, 16384)
    for payload, enc, meta, kind in cases:
        with pytest.raises(InputRejected) as e:
            frame_from_sample("c", payload, enc, None if meta is None else json.dumps(meta).encode(), LIMITS)
        assert e.value.kind == kind, (kind, e.value)
    # a DCI-4K frame is served; its 64 ROIs 2 px high are each refused, the frame's other boxes kept
    f = frame_from_sample("c", jpeg(scene(4096, 2160, seed=3), quality=70), "image/jpeg", None, LIMITS)
    assert (f.width, f.height) == (4096, 2160)
    boxes = [[0, 30 * i, 4096, 30 * i + 2] for i in range(64)] + [[100, 100, 400, 300]]
    rois = parse_rois(json.dumps({"seq": 1, "boxes": boxes}).encode(), 1 << 20, 128)
    bad: list[str] = []
    mode, kept = crop_boxes(rois, None, f.width, f.height, lambda k, d: bad.append(k), min_side=8)
    assert bad == ["roi_too_small"] * 64 and [b for b, _, _ in kept] == [[100, 100, 400, 300]]


def test_only_the_declared_format_is_decoded():
    img = scene(96, 64, seed=1)
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    for ext in (".bmp", ".tiff", ".webp", ".ppm", ".jp2"):
        ok, buf = cv2.imencode(ext, bgr)
        if not ok:
            continue
        for enc in ("image/jpeg", "image/png", ""):
            with pytest.raises(InputRejected) as e:
                frame_from_sample("c", buf.tobytes(), enc, None, LIMITS)
            assert e.value.kind == "unknown_encoding", (ext, enc)
    with pytest.raises(InputRejected) as e:  # a PNG declared as JPEG is not decoded either
        frame_from_sample("c", cv2.imencode(".png", bgr)[1].tobytes(), "image/jpeg", None, LIMITS)
    assert e.value.kind == "unknown_encoding"
    # valid files with trailing bytes are served, pixel for pixel
    data = jpeg(img)
    ref = decode_image(data)
    for extra in (b"\x00" * 65, np.random.default_rng(2).bytes(5000), b"\xff\xd9junk"):
        np.testing.assert_array_equal(frame_from_sample("c", data + extra, "image/jpeg", None, LIMITS).image, ref)
    png = cv2.imencode(".png", bgr)[1].tobytes()
    np.testing.assert_array_equal(frame_from_sample("c", png + b"\x01" * 300, "image/png", None, LIMITS).image, img)
    # a JPEG cut inside its scan (no end marker after it) is refused
    with pytest.raises(InputRejected) as e:
        frame_from_sample("c", data[: len(data) * 2 // 3], "image/jpeg", None, LIMITS)
    assert e.value.kind == "bad_image"
    # an attachment nested 100k deep is a bad attachment, not a bad image
    with pytest.raises(InputRejected) as e:
        frame_from_sample("c", png, "image/png", b"[" * 100_000 + b"]" * 100_000, LIMITS)
    assert e.value.kind == "bad_attachment"


DECODE_SCRIPT = r"""
import json, logging, sys
import numpy as np, cv2
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
from a4d_edge.runtime import native_log
from a4d_edge.runtime.intake import frame_from_sample
from a4d_edge.errors import InputRejected
native_log.install()
rng = np.random.default_rng(0)
img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (0, 0), 3)
jpg = cv2.imencode(".jpg", img)[1].tobytes()
png = cv2.imencode(".png", img)[1].tobytes()
out = {}
cases = {"truncated_eoi": (jpg[: len(jpg) // 2] + b"\xff\xd9", "image/jpeg"),
         "png_corrupt": (png[:100] + bytes([png[100] ^ 0xFF]) + png[101:], "image/png"),
         "good": (jpg, "image/jpeg")}
for name, (data, enc) in cases.items():
    for _ in range(3):
        try:
            frame_from_sample("c", data, enc, None, 1 << 20)
            out[name] = ["served", ""]
        except InputRejected as e:
            out[name] = [e.kind, e.detail]
out["counts"] = native_log.current().snapshot()
native_log.uninstall()
print(json.dumps(out))
"""


def test_decoder_warnings_refuse_the_frame_and_never_reach_raw_stderr(tmp_path):
    out, stderr = run_json_script(DECODE_SCRIPT, tmp_path, timeout=120)
    assert out["truncated_eoi"][0] == "bad_image" and "libjpeg" in out["truncated_eoi"][1], out
    assert out["png_corrupt"][0] == "bad_image" and "libpng" in out["png_corrupt"][1], out
    assert out["good"][0] == "served"
    assert out["counts"]["by_source"].get("libjpeg", 0) >= 3 and out["counts"]["by_source"].get("libpng", 0) >= 3
    # every line on stderr is a log record: nothing raw from libjpeg/libpng
    raw = [ln for ln in stderr.splitlines() if ln.strip() and not ln[:4].isdigit()]
    assert raw == [], raw
    assert "Corrupt JPEG data" in stderr  # ... but the decoder's words are in the log


def test_runtime_refuses_the_amplification_inputs_and_keeps_answering(start_runtime):
    port = free_port()
    with start_runtime(port, settings={"limits": {"roi_wait_ms": 200}}) as (rt, session):
        col = Collector(session, "r1")
        inputs = [i for i in amplification_inputs() if i.name != "png_16384x16384_zeros"]
        seq, big_seq = 100, None
        for inp in inputs:
            seq += 1
            if inp.rois is not None:
                big_seq = seq
                msg = json.loads(inp.rois)
                msg["seq"] = seq
                session.put(rois_key("r1", "cam0"), json.dumps(msg).encode(), congestion_control=BLOCK)
            att = inp.attachment_bytes(seq)
            session.put(image_key("r1", "cam0"), inp.payload, encoding=zenoh.Encoding(inp.encoding),
                        attachment=att, congestion_control=BLOCK)
            if inp.expect:
                deadline = time.monotonic() + 10
                while status(session, "r1")["errors"].get(inp.expect, 0) < 1 and time.monotonic() < deadline:
                    time.sleep(0.02)
            else:
                assert col.wait(lambda s=seq: any(m["seq"] == s for m in col.json_of(AFFORDANCES)), 10), rt.log()
            seq += 1
            put_frame(session, "r1", "cam0", seq, fmt="png", rois=False)
            assert col.wait(lambda s=seq: any(m["seq"] == s for m in col.json_of(AFFORDANCES)), 10), rt.log()
        st = status(session, "r1")
        msgs = {m["seq"]: m for m in col.json_of(AFFORDANCES)}
    errors = st["errors"]
    assert errors.get("bad_aspect_ratio", 0) == 2 and errors.get("roi_too_small", 0) == 64, errors
    big = msgs[big_seq]  # the 4096×2160 frame: served, with no crop left
    assert big["image_size"] == [4096, 2160] and big["crops"] == [] and big["rois"] == "detector"
    cam = st["cameras"]["cam0"]
    # ... and never decoded: its ROIs were all refused before a pixel was needed; every other frame was
    assert cam["decode_scales"] == {"0": 1, "1": cam["frames_in"] - sum(cam["frame_errors"].values()) - 1}, cam
    assert cam["frames_in"] == cam["frames_out"] + sum(cam["frame_errors"].values())
