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
from collections.abc import Callable, Sequence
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
    # 1 = decoded at full size; 2, 4, 8 = libjpeg decoded it at that fraction (``image`` is
    # the reduced picture, ``full_size`` the frame's real size, which boxes and messages use);
    # 0 = not decoded (``image`` is empty: no box of the frame is served).
    scale: int = 1
    full_size: tuple[int, int] | None = None

    @property
    def width(self) -> int:
        return int(self.full_size[0]) if self.full_size else int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.full_size[1]) if self.full_size else int(self.image.shape[0])

    def in_image(self, box: Sequence[float]) -> list[float]:
        """A box in frame coordinates → the same box in ``image`` coordinates (scaled down)."""
        f = float(self.scale)
        return [float(v) / f for v in box]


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
# libjpeg's DCT-domain scaling: it decodes 1/2, 1/4 or 1/8 of each side (rounded up) for a
# fraction of the work of a full decode and then a resize. EXIF orientation is ignored, as the
# full decode (IMREAD_UNCHANGED) ignores it: boxes are in the header's pixel grid either way.
REDUCED_FLAGS = {s: flag | cv2.IMREAD_IGNORE_ORIENTATION for s, flag in
                 ((2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4), (8, cv2.IMREAD_REDUCED_COLOR_8))}
# (width, height) of the frame from its header → the scale to decode it at (1 = full)
ScaleChooser = Callable[[int, int], int]
NOT_DECODED = 0  # a chooser's answer: the frame's pixels are not needed (its boxes were all refused)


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


def _decode_jpeg_reduced(data: bytes, scale: int) -> np.ndarray:
    """A JPEG decoded at 1/``scale`` by libjpeg; the same refusals as :func:`decode_image`."""
    header = read_header(data, expect="jpeg")
    if data.find(b"\xff\xd9", header.scan_offset) < 0:
        raise InputRejected("bad_image", f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    if header.bit_depth > 8:
        raise InputRejected("bad_depth", f"jpeg with {header.bit_depth}-bit samples; only 8-bit images are accepted")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), REDUCED_FLAGS[scale])
    if img is None:
        raise InputRejected("bad_image", f"could not decode {len(data)} bytes as jpeg")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_payload(data: bytes, encoding: str, meta: dict[str, Any], limits: FrameLimits | None = None) -> np.ndarray:
    """Bytes of the declared ``encoding`` → RGB uint8, after the size checks; never half-decoded."""
    return decode_payload_scaled(data, encoding, meta, limits)[0]


def decode_payload_scaled(data: bytes, encoding: str, meta: dict[str, Any], limits: FrameLimits | None = None,
                          choose_scale: ScaleChooser | None = None) -> tuple[np.ndarray, int]:
    """:func:`decode_payload` → (RGB uint8, scale), optionally at a reduced scale.

    ``choose_scale`` is asked with the frame's size from its header; a scale of 2, 4 or 8
    decodes a JPEG that much smaller (each side rounded up), 1 at full size, and
    :data:`NOT_DECODED` (0) not at all: an empty image, for a frame none of whose boxes will
    be served (every detector box refused), so a frame of thin ROIs costs its header only.
    """
    limits = limits or FrameLimits()
    if encoding in schema.RAW_ENCODINGS:
        w, h = meta.get("width"), meta.get("height")
        if not w or not h:
            raise InputRejected("bad_raw_size", f"raw {encoding} frame without width/height in its attachment")
        check_size(int(w), int(h), limits, f"raw {encoding} frame")
        if len(data) != w * h * 3:
            raise InputRejected("bad_raw_size", f"raw {encoding} {w}x{h} needs {w * h * 3} bytes, got {len(data)}")
        img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        return (cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if encoding == "bgr8" else img.copy()), 1
    if encoding not in _DECODER:
        raise InputRejected("unknown_encoding", f"encoding {encoding!r}")
    header = read_header(data, expect=encoding)  # unknown_encoding if the payload is another format
    check_size(header.width, header.height, limits, encoding.upper())
    decoder = _DECODER[encoding]
    scale = choose_scale(header.width, header.height) if choose_scale is not None else 1
    if scale == NOT_DECODED:  # no box of the frame needs a pixel: its header was all the work
        return np.zeros((0, 0, 3), np.uint8), NOT_DECODED
    if scale not in REDUCED_FLAGS or encoding != "jpeg":  # only libjpeg decodes at a fraction
        scale = 1
    failure: InputRejected | None = None
    decoded: np.ndarray | None = None
    with native_log.decoding(decoder) as messages:
        try:
            # both raise InputRejected with its own kind
            decoded = _decode_jpeg_reduced(data, scale) if scale > 1 else decode_image(data, expect=encoding)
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
    return decoded, scale


def frame_from_sample(camera: str, payload: bytes, zenoh_encoding: str, attachment: bytes | None,
                      limits: FrameLimits | int, received_ns: int | None = None,
                      choose_scale: Callable[[int | None, int, int], int] | None = None) -> Frame:
    """One camera sample → :class:`Frame`; ``limits`` may be just the payload limit (bytes).

    ``choose_scale(seq, width, height)`` (optional) picks a reduced JPEG decode once the
    frame's seq and size are known and before any pixel is decoded.
    """
    lim = limits if isinstance(limits, FrameLimits) else FrameLimits(max_payload_bytes=int(limits))
    received_ns = time.time_ns() if received_ns is None else received_ns
    t0 = time.perf_counter()
    if len(payload) > lim.max_payload_bytes:
        raise InputRejected("payload_too_large", f"{len(payload)} bytes is over the {lim.max_payload_bytes}-byte limit")
    meta = parse_attachment(attachment, lim.max_attachment_bytes)
    encoding = detect_encoding(zenoh_encoding, meta, payload)
    seq = meta.get("seq")
    chooser: ScaleChooser | None = None
    if choose_scale is not None:
        def chooser(w: int, h: int) -> int:
            return choose_scale(seq, w, h)
    image, scale = decode_payload_scaled(payload, encoding, meta, lim, chooser)
    full = None
    if scale != 1:
        header = read_header(payload, expect=encoding)
        full = (int(header.width), int(header.height))
    return Frame(camera=camera, seq=seq, stamp_ns=int(meta.get("stamp_ns", received_ns)), image=image,
                 encoding=encoding, received_ns=received_ns, decode_ms=(time.perf_counter() - t0) * 1e3,
                 scale=scale, full_size=full)


__all__ = ["Frame", "FrameLimits", "UNDECLARED", "REDUCED_FLAGS", "NOT_DECODED", "check_size", "parse_attachment",
           "detect_encoding", "decode_payload", "decode_payload_scaled", "frame_from_sample"]
