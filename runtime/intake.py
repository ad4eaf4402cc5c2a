"""Camera frame intake: bounded work per input, decoded to RGB, every bad input named.

Before anything is allocated for a frame, its size is read from the header (JPEG SOF,
PNG IHDR, or the raw frame's attachment) and checked against :class:`FrameLimits`:
pixel count, aspect ratio and side length, each refused under its own kind. Only the
declared format is decoded (the attachment's ``encoding``, else the sample's Zenoh
encoding, else the magic bytes when nothing was declared); anything else is
``unknown_encoding``, whatever OpenCV could make of it. A JPEG its decoder warned about
(corrupt or truncated data that libjpeg would fill in with grey) is ``bad_image``: the
warning is read through :mod:`.native_log` when the process captured its stderr. The
JPEG/PNG decode is :func:`a4d_edge.bounded_decode.decode_bounded`, the same code the
discovery peer's intake uses; this module adds raw frames, attachments and encodings.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from a4d_edge import schema
from a4d_edge.bounded_decode import NOT_DECODED, REDUCED_FLAGS, ImageLimits, check_size, decode_bounded
from a4d_edge.errors import InputKind, InputRejected
from a4d_edge.preprocess import read_header, sniff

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


# The bounded decode itself is shared with the discovery peer and the console (a4d_edge/bounded_decode.py).
FrameLimits = ImageLimits  # what one frame may cost; the defaults mirror ``runtime.config.Limits``
_MIME = {"image/jpeg": "jpeg", "image/png": "png"}
# Zenoh encodings that declare nothing: then the magic bytes decide.
UNDECLARED = ("", "zenoh/bytes", "application/octet-stream")
# (width, height) of the frame from its header → the scale to decode it at (1 = full)
ScaleChooser = Callable[[int, int], int]
# (seq, width, height) of the frame from its attachment and header → the scale to decode it at
SeqScaleChooser = Callable[[int | None, int, int], int]


class EncodedFrame(Protocol):
    """A frame as a source received it, not decoded yet: what a camera inbox holds.

    The camera's worker decodes it, so nothing heavy runs where the frame arrived;
    ``choose_scale(seq, width, height)`` (optional) is asked once the frame's seq and size
    are known, before any pixel is decoded. Refused input raises
    :class:`~a4d_edge.errors.InputRejected` with its kind.
    """

    def decode(self, choose_scale: SeqScaleChooser | None = None) -> Frame: ...


def parse_attachment(raw: bytes | None, max_bytes: int = FrameLimits.max_attachment_bytes) -> dict[str, Any]:
    if not raw:
        return {}
    if len(raw) > max_bytes:
        raise InputRejected(InputKind.BAD_ATTACHMENT,
                            f"attachment of {len(raw)} bytes is over the {max_bytes}-byte limit")
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise InputRejected(InputKind.BAD_ATTACHMENT, f"attachment of {len(raw)} bytes is not JSON") from None
    except RecursionError:
        raise InputRejected(InputKind.BAD_ATTACHMENT, f"attachment of {len(raw)} bytes is nested too deeply") from None
    try:
        validated: dict[str, Any] = schema.validate(schema.IMAGE_META, meta)
    except schema.SchemaError as e:
        raise InputRejected(InputKind.BAD_ATTACHMENT, str(e)) from None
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
        raise InputRejected(InputKind.UNKNOWN_ENCODING, f"no declared encoding, and the payload is "
                            f"{fmt or 'no known format'} (only JPEG, PNG and raw rgb8/bgr8 are decoded)")
    raise InputRejected(InputKind.UNKNOWN_ENCODING, f"declared encoding {enc!r} is not one the runtime decodes "
                        f"({', '.join(schema.IMAGE_ENCODINGS)})")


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
            raise InputRejected(InputKind.BAD_RAW_SIZE, f"raw {encoding} frame without width/height in its attachment")
        check_size(int(w), int(h), limits, f"raw {encoding} frame")
        if len(data) != w * h * 3:
            raise InputRejected(InputKind.BAD_RAW_SIZE,
                                f"raw {encoding} {w}x{h} needs {w * h * 3} bytes, got {len(data)}")
        img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        return (cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if encoding == "bgr8" else img.copy()), 1
    decoded, scale, _ = decode_bounded(data, encoding, limits, choose_scale, capture=native_log.decoding)
    return decoded, scale


def frame_from_sample(camera: str, payload: bytes, zenoh_encoding: str, attachment: bytes | None,
                      limits: FrameLimits | int, received_ns: int | None = None,
                      choose_scale: SeqScaleChooser | None = None) -> Frame:
    """One camera sample → :class:`Frame`; ``limits`` may be just the payload limit (bytes).

    ``choose_scale(seq, width, height)`` (optional) picks a reduced JPEG decode once the
    frame's seq and size are known and before any pixel is decoded.
    """
    lim = limits if isinstance(limits, FrameLimits) else FrameLimits(max_payload_bytes=int(limits))
    received_ns = time.time_ns() if received_ns is None else received_ns
    t0 = time.perf_counter()
    if len(payload) > lim.max_payload_bytes:
        raise InputRejected(InputKind.PAYLOAD_TOO_LARGE,
                            f"{len(payload)} bytes is over the {lim.max_payload_bytes}-byte limit")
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


__all__ = ["Frame", "FrameLimits", "EncodedFrame", "SeqScaleChooser", "UNDECLARED",
           "REDUCED_FLAGS", "NOT_DECODED", "check_size", "parse_attachment",
           "detect_encoding", "decode_payload", "decode_payload_scaled", "frame_from_sample"]
