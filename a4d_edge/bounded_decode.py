"""One bounded decode for every image that enters from outside (runtime frames, the peer's crops).

Before a pixel is allocated, the size is read from the header (JPEG SOF, PNG IHDR:
:func:`a4d_edge.preprocess.read_header`) and checked against :class:`ImageLimits` — pixel
count, aspect ratio and side length, each refused under its own kind
(``too_many_pixels``, ``bad_aspect_ratio``, ``side_too_long``). Only the declared format
is decoded (``unknown_encoding`` otherwise), a JPEG without an end-of-image marker after
its scan is ``bad_image``, and so is one its decoder warned about when the caller captures
the decoder's stderr (the runtime does, ``a4d_edge.runtime.native_log``).

A 633-byte JPEG can declare 20000×20000 pixels: decoded whole, it costs 1.2 GB and
seconds. Here it costs its header. The runtime (``runtime/intake.py``), the discovery
peer's intake and the console's Live page all go through :func:`decode_bounded`.

Lean: numpy, OpenCV and the project's own lean modules only (no torch, sklearn, pybullet).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import InputKind, InputRejected
from .preprocess import ImageHeader, decode_image, read_header

# The kinds a size check refuses with (a caller may fold them into one of its own, e.g. the peer's too_large).
SIZE_KINDS = (InputKind.TOO_MANY_PIXELS, InputKind.BAD_ASPECT_RATIO, InputKind.SIDE_TOO_LONG)
DECODERS = {"jpeg": "libjpeg", "png": "libpng"}
# libjpeg's DCT-domain scaling: it decodes 1/2, 1/4 or 1/8 of each side (rounded up). EXIF orientation is
# ignored, as the full decode (IMREAD_UNCHANGED) ignores it: boxes are in the header's pixel grid either way.
REDUCED_FLAGS = {s: flag | cv2.IMREAD_IGNORE_ORIENTATION for s, flag in
                 ((2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4), (8, cv2.IMREAD_REDUCED_COLOR_8))}
NOT_DECODED = 0  # a scale chooser's answer: the image's pixels are not needed
# (width, height) from the header → the scale to decode at (1 = full, 2/4/8 reduced JPEG, 0 = not at all)
ScaleChooser = Callable[[int, int], int]
# decoder name → a context whose list receives the decoder's warnings written while it is open
Capture = Callable[[str], AbstractContextManager[list[str]]]


@dataclass(frozen=True)
class ImageLimits:
    """What one image may cost; the defaults mirror the runtime's ``limits.*``."""

    max_payload_bytes: int = 8 << 20
    max_pixels: int = 4096 * 2304  # 9.4 Mpx: DCI 4K (4096×2160) fits
    max_side: int = 8192
    max_aspect: float = 16.0
    max_attachment_bytes: int = 64 << 10


def check_size(width: int, height: int, limits: ImageLimits, what: str) -> None:
    """Refuse an image by its declared size: ``too_many_pixels``, ``bad_aspect_ratio``, ``side_too_long``."""
    if width * height > limits.max_pixels:
        raise InputRejected(InputKind.TOO_MANY_PIXELS, f"{what} of {width}x{height} = {width * height} pixels is over "
                            f"the limit of {limits.max_pixels}")
    if max(width, height) > limits.max_aspect * min(width, height):
        raise InputRejected(InputKind.BAD_ASPECT_RATIO, f"{what} of {width}x{height} has an aspect ratio over "
                            f"{limits.max_aspect:g}:1")
    if max(width, height) > limits.max_side:
        raise InputRejected(InputKind.SIDE_TOO_LONG, f"{what} of {width}x{height} has a side over {limits.max_side} px")


@contextlib.contextmanager
def _no_capture(source: str) -> Iterator[list[str]]:
    yield []


def _decode_jpeg_reduced(data: bytes, header: ImageHeader, scale: int) -> np.ndarray:
    """A JPEG decoded at 1/``scale`` by libjpeg; the same refusals as :func:`decode_image`."""
    if data.find(b"\xff\xd9", header.scan_offset) < 0:
        raise InputRejected(InputKind.BAD_IMAGE, f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    if header.bit_depth > 8:
        raise InputRejected(InputKind.BAD_DEPTH,
                            f"jpeg with {header.bit_depth}-bit samples; only 8-bit images are accepted")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), REDUCED_FLAGS[scale])
    if img is None:
        raise InputRejected(InputKind.BAD_IMAGE, f"could not decode {len(data)} bytes as jpeg")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_bounded(data: bytes, encoding: str, limits: ImageLimits | None = None,
                   choose_scale: ScaleChooser | None = None,
                   capture: Capture | None = None) -> tuple[np.ndarray, int, ImageHeader]:
    """JPEG/PNG bytes of the declared ``encoding`` → (RGB uint8, scale, header), after the size checks.

    Raises :class:`InputRejected` (never half-decodes): a payload over
    ``limits.max_payload_bytes`` is ``payload_too_large`` unread, one that is not the declared
    format ``unknown_encoding``, a size over the limits one of :data:`SIZE_KINDS` before any
    pixel is decoded. ``choose_scale`` is asked with the header's size: 2, 4, 8 decode a JPEG
    that much smaller, :data:`NOT_DECODED` not at all (an empty image). ``capture(decoder)``
    (optional) collects the decoder's warnings: a JPEG it warned about is ``bad_image``.
    """
    limits = limits or ImageLimits()
    if len(data) > limits.max_payload_bytes:
        raise InputRejected(InputKind.PAYLOAD_TOO_LARGE,
                            f"{len(data)} bytes is over the {limits.max_payload_bytes}-byte limit")
    if encoding not in DECODERS:
        raise InputRejected(InputKind.UNKNOWN_ENCODING, f"encoding {encoding!r}")
    header = read_header(data, expect=encoding)  # unknown_encoding if the payload is another format
    check_size(header.width, header.height, limits, encoding.upper())
    decoder = DECODERS[encoding]
    scale = choose_scale(header.width, header.height) if choose_scale is not None else 1
    if scale == NOT_DECODED:
        return np.zeros((0, 0, 3), np.uint8), NOT_DECODED, header
    if scale not in REDUCED_FLAGS or encoding != "jpeg":  # only libjpeg decodes at a fraction
        scale = 1
    failure: InputRejected | None = None
    decoded: np.ndarray | None = None
    with (capture or _no_capture)(decoder) as messages:
        try:
            if scale > 1:
                decoded = _decode_jpeg_reduced(data, header, scale)
            else:  # the header read above, not read again
                decoded = decode_image(data, expect=encoding, header=header)
        except InputRejected as e:
            failure = e
        except cv2.error as e:  # pragma: no cover - OpenCV raising instead of returning None
            failure = InputRejected(InputKind.BAD_IMAGE, f"OpenCV: {e}")
    if failure is not None:
        said = f" ({decoder}: {messages[0]})" if messages else ""
        raise InputRejected(failure.kind, failure.detail + said)
    if encoding == "jpeg" and messages:
        # libjpeg warns and fills in what is missing: a corrupt or truncated image, not a picture
        raise InputRejected(InputKind.BAD_IMAGE, f"corrupt JPEG ({len(data)} bytes), {decoder} warned: {messages[0]}")
    if decoded is None:  # pragma: no cover - decode_image returns an image or raises
        raise InputRejected(InputKind.BAD_IMAGE, f"could not decode {len(data)} bytes as {encoding}")
    return decoded, scale, header


__all__ = ["ImageLimits", "SIZE_KINDS", "DECODERS", "REDUCED_FLAGS", "NOT_DECODED", "ScaleChooser", "Capture",
           "check_size", "decode_bounded"]
