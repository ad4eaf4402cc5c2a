"""Camera frame intake: newest frame only, decoded to RGB, every bad input named.

Zenoh's callbacks run on its receive threads; doing a decode there would block the
session and queue stale frames. So each camera's subscriber uses ``RingChannel(1)`` (the
newest sample replaces an unread one) and a worker thread does a blocking ``recv()``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from a4d_edge import schema
from a4d_edge.errors import InputRejected
from a4d_edge.preprocess import decode_image


@dataclass
class Frame:
    camera: str
    seq: int | None
    stamp_ns: int
    image: np.ndarray  # RGB uint8 [h, w, 3]
    encoding: str
    received_ns: int
    decode_ms: float
    source: str = "zenoh"

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


_MIME = {"image/jpeg": "jpeg", "image/png": "png"}


def parse_attachment(raw: bytes | None) -> dict[str, Any]:
    if not raw:
        return {}
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise InputRejected("bad_attachment", f"attachment of {len(raw)} bytes is not JSON") from None
    try:
        return schema.validate(schema.IMAGE_META, meta)
    except schema.SchemaError as e:
        raise InputRejected("bad_attachment", str(e)) from None


def detect_encoding(zenoh_encoding: str, meta: dict[str, Any], data: bytes) -> str:
    """Attachment first, then the sample's encoding, then the file's magic bytes."""
    if "encoding" in meta:
        return str(meta["encoding"])
    mime, _, sch = (zenoh_encoding or "").partition(";")
    if mime in _MIME:
        return _MIME[mime]
    if sch in schema.RAW_ENCODINGS:
        return sch
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise InputRejected("unknown_encoding", f"encoding {zenoh_encoding!r} and no known magic bytes")


def decode_payload(data: bytes, encoding: str, meta: dict[str, Any]) -> np.ndarray:
    """Bytes → RGB uint8, refusing truncated files instead of half-decoding them."""
    if encoding in schema.RAW_ENCODINGS:
        w, h = meta.get("width"), meta.get("height")
        if not w or not h:
            raise InputRejected("bad_raw_size", f"raw {encoding} frame without width/height in its attachment")
        if len(data) != w * h * 3:
            raise InputRejected("bad_raw_size", f"raw {encoding} {w}x{h} needs {w * h * 3} bytes, got {len(data)}")
        img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if encoding == "bgr8" else img.copy()
    if encoding == "jpeg" and b"\xff\xd9" not in data[-64:]:
        # libjpeg "decodes" a truncated file, filling the rest with grey: refuse it.
        raise InputRejected("bad_image", f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    if encoding == "png" and b"IEND" not in data[-16:]:
        raise InputRejected("bad_image", f"truncated PNG ({len(data)} bytes, no IEND chunk)")
    try:
        return decode_image(data)  # raises InputRejected with its own kind (bad_image, bad_depth)
    except cv2.error as e:  # pragma: no cover - OpenCV raising instead of returning None
        raise InputRejected("bad_image", f"OpenCV: {e}") from None


def frame_from_sample(camera: str, payload: bytes, zenoh_encoding: str, attachment: bytes | None,
                      max_payload: int, received_ns: int | None = None) -> Frame:
    received_ns = time.time_ns() if received_ns is None else received_ns
    t0 = time.perf_counter()
    if len(payload) > max_payload:
        raise InputRejected("payload_too_large", f"{len(payload)} bytes is over the {max_payload}-byte limit")
    meta = parse_attachment(attachment)
    encoding = detect_encoding(zenoh_encoding, meta, payload)
    image = decode_payload(payload, encoding, meta)
    return Frame(camera=camera, seq=meta.get("seq"), stamp_ns=int(meta.get("stamp_ns", received_ns)), image=image,
                 encoding=encoding, received_ns=received_ns, decode_ms=(time.perf_counter() - t0) * 1e3)
