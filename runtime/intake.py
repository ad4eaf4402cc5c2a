"""Camera frame intake: bounded work per input, decoded to RGB, every bad input named.

Before anything is allocated for a frame, its size is read from the header (JPEG SOF,
PNG IHDR, or the raw frame's attachment) and checked against :class:`FrameLimits`:
pixel count, aspect ratio and side length, each refused under its own kind. Only the
declared format is decoded (the attachment's ``encoding``, else the sample's Zenoh
encoding, else the magic bytes when nothing was declared); anything else is
``unknown_encoding``, whatever OpenCV could make of it. A JPEG its decoder warned about
(corrupt or truncated data that libjpeg would fill in with grey) is ``bad_image``: the
warning is read through :mod:`.native_log` when the process captured its stderr.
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
from a4d_edge.preprocess import decode_image, read_header, sniff

from . import native_log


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


@dataclass(frozen=True)
class FrameLimits:
    """What one frame may cost; the defaults mirror ``runtime.config.Limits``."""

    max_payload_bytes: int = 8 << 20
    max_pixels: int = 4096 * 2304  # 9.4 Mpx: DCI 4K (4096×2160) fits
    max_side: int = 8192
    max_aspect: float = 16.0
    max_attachment_bytes: int = 64 << 10


_MIME = {"image/jpeg": "jpeg", "image/png": "png"}
# Zenoh encodings that declare nothing: then the magic bytes decide.
UNDECLARED = ("", "zenoh/bytes", "application/octet-stream")
_DECODER = {"jpeg": "libjpeg", "png": "libpng"}


def check_size(width: int, height: int, limits: FrameLimits, what: str) -> None:
    """Refuse a frame by its declared size: ``too_many_pixels``, ``bad_aspect_ratio``, ``side_too_long``."""
    if width * height > limits.max_pixels:
        raise InputRejected("too_many_pixels", f"{what} of {width}x{height} = {width * height} pixels is over "
                            f"the limit of {limits.max_pixels}")
    if max(width, height) > limits.max_aspect * min(width, height):
        raise InputRejected("bad_aspect_ratio", f"{what} of {width}x{height} has an aspect ratio over "
                            f"{limits.max_aspect:g}:1")
    if max(width, height) > limits.max_side:
        raise InputRejected("side_too_long", f"{what} of {width}x{height} has a side over {limits.max_side} px")


def parse_attachment(raw: bytes | None, max_bytes: int = FrameLimits.max_attachment_bytes) -> dict[str, Any]:
    if not raw:
        return {}
    if len(raw) > max_bytes:
        raise InputRejected("bad_attachment", f"attachment of {len(raw)} bytes is over the {max_bytes}-byte limit")
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise InputRejected("bad_attachment", f"attachment of {len(raw)} bytes is not JSON") from None
    except RecursionError:
        raise InputRejected("bad_attachment", f"attachment of {len(raw)} bytes is nested too deeply") from None
    try:
        validated: dict[str, Any] = schema.validate(schema.IMAGE_META, meta)
    except schema.SchemaError as e:
        raise InputRejected("bad_attachment", str(e)) from None
    return validated


def detect_encoding(zenoh_encoding: str, meta: dict[str, Any], data: bytes) -> str:
    """The declared encoding: the attachment's, else the sample's; the magic bytes only when none is declared."""
    if "encoding" in meta:
        return str(meta["encoding"])  # the schema allows only IMAGE_ENCODINGS
    enc = zenoh_encoding or ""
    mime, _, sch = enc.partition(";")
    if mime in _MIME:
        return _MIME[mime]
    if sch in schema.RAW_ENCODINGS:
        return sch
    if enc in UNDECLARED or mime in UNDECLARED:
        fmt = sniff(data)
        if fmt in ("jpeg", "png"):
            return fmt
        raise InputRejected("unknown_encoding", f"no declared encoding, and the payload is "
                            f"{fmt or 'no known format'} (only JPEG, PNG and raw rgb8/bgr8 are decoded)")
    raise InputRejected("unknown_encoding", f"declared encoding {enc!r} is not one the runtime decodes "
                        f"({', '.join(schema.IMAGE_ENCODINGS)})")


def decode_payload(data: bytes, encoding: str, meta: dict[str, Any], limits: FrameLimits | None = None) -> np.ndarray:
    """Bytes of the declared ``encoding`` → RGB uint8, after the size checks; never half-decoded."""
    limits = limits or FrameLimits()
    if encoding in schema.RAW_ENCODINGS:
        w, h = meta.get("width"), meta.get("height")
        if not w or not h:
            raise InputRejected("bad_raw_size", f"raw {encoding} frame without width/height in its attachment")
        check_size(int(w), int(h), limits, f"raw {encoding} frame")
        if len(data) != w * h * 3:
            raise InputRejected("bad_raw_size", f"raw {encoding} {w}x{h} needs {w * h * 3} bytes, got {len(data)}")
        img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if encoding == "bgr8" else img.copy()
    if encoding not in _DECODER:
        raise InputRejected("unknown_encoding", f"encoding {encoding!r}")
    header = read_header(data, expect=encoding)  # unknown_encoding if the payload is another format
    check_size(header.width, header.height, limits, encoding.upper())
    decoder = _DECODER[encoding]
    failure: InputRejected | None = None
    decoded: np.ndarray | None = None
    with native_log.decoding(decoder) as messages:
        try:
            decoded = decode_image(data, expect=encoding)  # raises InputRejected with its own kind
        except InputRejected as e:
            failure = e
        except cv2.error as e:  # pragma: no cover - OpenCV raising instead of returning None
            failure = InputRejected("bad_image", f"OpenCV: {e}")
    if failure is not None:
        said = f" ({decoder}: {messages[0]})" if messages else ""
        raise InputRejected(failure.kind, failure.detail + said)
    if encoding == "jpeg" and messages:
        # libjpeg warns and fills in what is missing: a corrupt or truncated frame, not a picture
        raise InputRejected("bad_image", f"corrupt JPEG ({len(data)} bytes), {decoder} warned: {messages[0]}")
    if decoded is None:  # pragma: no cover - decode_image returns an image or raises
        raise InputRejected("bad_image", f"could not decode {len(data)} bytes as {encoding}")
    return decoded


def frame_from_sample(camera: str, payload: bytes, zenoh_encoding: str, attachment: bytes | None,
                      limits: FrameLimits | int, received_ns: int | None = None) -> Frame:
    """One camera sample → :class:`Frame`; ``limits`` may be just the payload limit (bytes)."""
    lim = limits if isinstance(limits, FrameLimits) else FrameLimits(max_payload_bytes=int(limits))
    received_ns = time.time_ns() if received_ns is None else received_ns
    t0 = time.perf_counter()
    if len(payload) > lim.max_payload_bytes:
        raise InputRejected("payload_too_large", f"{len(payload)} bytes is over the {lim.max_payload_bytes}-byte limit")
    meta = parse_attachment(attachment, lim.max_attachment_bytes)
    encoding = detect_encoding(zenoh_encoding, meta, payload)
    image = decode_payload(payload, encoding, meta, lim)
    return Frame(camera=camera, seq=meta.get("seq"), stamp_ns=int(meta.get("stamp_ns", received_ns)), image=image,
                 encoding=encoding, received_ns=received_ns, decode_ms=(time.perf_counter() - t0) * 1e3)


__all__ = ["Frame", "FrameLimits", "UNDECLARED", "check_size", "parse_attachment", "detect_encoding",
           "decode_payload", "frame_from_sample"]
