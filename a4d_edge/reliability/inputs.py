"""The fault campaign's inputs: camera frames fuzzed, amplifying or in a foreign format, bad attachments and ROIs.

Each :class:`Input` is one camera sample (payload, Zenoh encoding, attachment, the ROI
message sent before it) and, for the refused ones, the kind the runtime must count it under.
Deterministic for a seed; standard library, numpy and OpenCV only.
"""

from __future__ import annotations

import contextlib
import functools
import json
import random
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from a4d_edge.bench.fixtures import textured_frame


@dataclass(frozen=True)
class Input:
    """One camera sample: payload, Zenoh encoding, attachment (JSON-able or raw bytes), ROIs sent first."""

    name: str
    payload: bytes
    encoding: str = ""
    attachment: Mapping[str, Any] | bytes | None = None
    rois: bytes | None = None
    expect: str = ""  # the kind it should be refused under ("" = served)

    def attachment_bytes(self, seq: int | None = None) -> bytes | None:
        if self.attachment is None:
            return None if seq is None else json.dumps({"seq": seq}).encode()
        if isinstance(self.attachment, bytes):
            return self.attachment
        meta = dict(self.attachment)
        if seq is not None and "seq" not in meta:
            meta["seq"] = seq
        return json.dumps(meta).encode()


def scene(w: int = 320, h: int = 240, seed: int = 0) -> np.ndarray:
    """The campaign's camera frame: :func:`a4d_edge.bench.fixtures.textured_frame` with four blocks."""
    return textured_frame(w, h, seed, blocks=4)


def jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def png_of_zeros(width: int, height: int, rows: int | None = None) -> bytes:
    """An 8-bit RGB PNG of zeros, compressed in blocks of rows (never held decoded): 16384² is ~780 KB.

    ``rows``: only that many rows of image data (a header that promises more than follows).
    """
    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    comp = zlib.compressobj(9)
    n = height if rows is None else min(rows, height)
    block = bytes(1 + 3 * width) * 256
    parts = [comp.compress(block) for _ in range(n // 256)]
    parts.append(comp.compress(bytes(1 + 3 * width) * (n % 256)))
    idat = b"".join(parts) + comp.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_declaring(width: int, height: int) -> bytes:
    """A JPEG bomb: a 16×16 picture's scan (then EOI) under a frame header declaring ``width``×``height``.

    ~600 bytes; libjpeg would "decode" it whole, filling the missing scan with grey: 20000² is
    a 1.2 GB picture. Sides up to 65535 (the SOF field's 16 bits).
    """
    data = bytearray(jpeg(np.full((16, 16, 3), 128, np.uint8)))
    pos = data.find(b"\xff\xc0")
    if pos < 0:  # pragma: no cover - OpenCV writes baseline JPEGs
        raise RuntimeError("no baseline frame header in OpenCV's JPEG")
    data[pos + 5:pos + 7] = int(height).to_bytes(2, "big")
    data[pos + 7:pos + 9] = int(width).to_bytes(2, "big")
    return bytes(data)


@functools.lru_cache(maxsize=1)
def _amplification_inputs() -> tuple[Input, ...]:
    thin = jpeg(np.zeros((2, 65500, 3), np.uint8))
    big = png_of_zeros(16384, 16384)
    raw = bytes(65536 * 2 * 3)
    frame = jpeg(scene(4096, 2160, seed=3), quality=80)
    boxes = [[0, 30 * i, 4096, 30 * i + 2] for i in range(64)]
    return (
        Input("jpeg_65500x2", thin, "image/jpeg", expect="bad_aspect_ratio"),
        Input("png_16384x16384_zeros", big, "image/png", expect="too_many_pixels"),
        Input("raw_65536x2", raw, "image/x-raw;rgb8", {"encoding": "rgb8", "width": 65536, "height": 2},
              expect="bad_aspect_ratio"),
        Input("4096x2160_with_64_rois_2px", frame, "image/jpeg",
              rois=json.dumps({"boxes": boxes}).encode(), expect=""),
    )


def amplification_inputs() -> list[Input]:
    """Four small inputs that make an unbounded decoder do huge work (docs/runtime.md, bounded work).

    The last one is served (the frame is fine); its 64 boxes are refused as ``roi_too_small``.
    Made once per process (the PNG takes seconds to compress).
    """
    return list(_amplification_inputs())


def bit_flipped(base: bytes, rng: random.Random, n: int) -> list[Input]:
    out = []
    for i in range(n):
        data = bytearray(base)
        for _ in range(rng.randint(1, 4)):
            pos = rng.randrange(2, len(data))
            data[pos] ^= 1 << rng.randrange(8)
        out.append(Input(f"bitflip{i}", bytes(data), "image/jpeg"))
    return out


def truncated_with_eoi(base: bytes, rng: random.Random, n: int) -> list[Input]:
    """Cut inside the scan, end-of-image marker appended: libjpeg would fill the rest with grey."""
    out = []
    for i in range(n):
        cut = rng.randrange(len(base) // 4, len(base) - 64)
        out.append(Input(f"truncated{i}", base[:cut] + b"\xff\xd9", "image/jpeg", expect="bad_image"))
    return out


def foreign_formats(img: np.ndarray, n: int) -> list[Input]:
    """BMP, TIFF, WebP, PPM, JP2 (those this OpenCV encodes) declared as JPEG or PNG: unknown_encoding."""
    blobs = []
    for ext in (".bmp", ".tiff", ".webp", ".ppm", ".jp2"):
        with contextlib.suppress(cv2.error):
            ok, buf = cv2.imencode(ext, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if ok:
                blobs.append((ext, buf.tobytes()))
    out = []
    for i in range(n):
        ext, data = blobs[i % len(blobs)]
        declared = ("image/jpeg", "image/png")[i % 2]
        out.append(Input(f"{ext[1:]}_as_{declared.split('/')[1]}{i}", data, declared, expect="unknown_encoding"))
    return out


def trailing_bytes(base: bytes, rng: random.Random, n: int) -> list[Input]:
    """Valid JPEGs followed by 65..4096 bytes of junk: must be served."""
    return [Input(f"trailing{i}", base + rng.randbytes(rng.randint(65, 4096)), "image/jpeg") for i in range(n)]


def bad_attachments(good_png: bytes) -> list[Input]:
    deep = b"[" * 100_000 + b"]" * 100_000
    return [
        Input("attachment_nested_100k", good_png, "image/png", deep, expect="bad_attachment"),
        Input("attachment_not_json", good_png, "image/png", b"\xff\xfe not json", expect="bad_attachment"),
        Input("attachment_seq_2^63", good_png, "image/png", {"seq": 1 << 63}, expect="bad_attachment"),
        Input("attachment_seq_1e30", good_png, "image/png", {"seq": 10 ** 30}, expect="bad_attachment"),
        Input("attachment_negative_width", good_png, "image/png", {"width": -4, "height": 2}, expect="bad_attachment"),
        Input("attachment_1MB", good_png, "image/png", b'{"pad": "' + b"x" * (1 << 20) + b'"}',
              expect="bad_attachment"),
        Input("raw_without_size", bytes(300), "image/x-raw;rgb8", {"encoding": "rgb8"}, expect="bad_raw_size"),
        Input("raw_wrong_size", bytes(300), "", {"encoding": "bgr8", "width": 10, "height": 20},
              expect="bad_raw_size"),
        Input("text_plain", b"hello", "text/plain", expect="unknown_encoding"),
        Input("png_16bit", cv2.imencode(".png", np.full((16, 16, 3), 4000, np.uint16))[1].tobytes(), "image/png",
              expect="bad_depth"),
    ]


def bad_rois(seq: int) -> list[bytes]:
    """ROI messages a detector should never send (each is counted; the frame after is still served)."""
    return [
        b"{not json",
        b"[" * 50_000 + b"]" * 50_000,
        json.dumps({"seq": seq, "boxes": "all"}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 10, 10]] * 500}).encode(),
        json.dumps({"seq": 10 ** 30, "boxes": [[0, 0, 10, 10]]}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 10, 10]], "object_ids": [1, 2, 3]}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 1, 1]], "task": "x" * 200_000}).encode(),
    ]


def flood_inputs() -> list[Input]:
    """Good and bad frames for the mixed flood (cheap to refuse, so the flood stays short)."""
    good_png, good_jpeg = png(scene(160, 120, seed=5)), jpeg(scene(160, 120, seed=6))
    raw = scene(160, 120, seed=7)
    return [Input("png", good_png, "image/png"), Input("jpeg", good_jpeg, "image/jpeg"),
            Input("raw", raw.tobytes(), "", {"encoding": "rgb8", "width": 160, "height": 120}),
            Input("trunc", good_jpeg[: len(good_jpeg) // 2], "image/jpeg"),
            Input("trunc_eoi", good_jpeg[: len(good_jpeg) // 2] + b"\xff\xd9", "image/jpeg"),
            Input("bmp", cv2.imencode(".bmp", raw)[1].tobytes(), "image/jpeg"),
            Input("nested", good_png, "image/png", b"[" * 20_000 + b"]" * 20_000),
            Input("text", b"hi", "text/plain"),
            Input("raw_size", bytes(99), "", {"encoding": "rgb8", "width": 10, "height": 10}),
            Input("huge_header", png_of_zeros(9000, 9000, rows=16), "image/png"),
            Input("thin", jpeg(np.zeros((2, 4000, 3), np.uint8)), "image/jpeg"),
            Input("big_seq", good_png, "image/png", {"seq": 10 ** 30})]
