"""Crop-and-resize shared by training, export verification and the runtime.

Only the geometry happens here (decode, crop, resize to the model's input size, uint8
RGB); dtype cast, mean/std and layout happen inside the fused graph. Training images go
through this same function, so the runtime sees exactly the pixels the model learnt from
(preprocessing drift flips decisions: docs/design.md §2).

Work per input is bounded: :func:`read_header` reads a JPEG's SOF or a PNG's IHDR without
decoding (so a caller can refuse 16384² pixels before allocating them), :func:`decode_image`
decodes only the format it was told to expect, and :func:`prepare` refuses a crop whose
resize intermediate would exceed :data:`MAX_INTERMEDIATE` model inputs (a 2 px side scaled up
to the model size would otherwise build millions of pixels per crop; docs/runtime.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from .errors import InputKind, InputRejected, UserInputError

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)

_INTERPOLATION = {"bicubic": cv2.INTER_CUBIC, "bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA,
                  "nearest": cv2.INTER_NEAREST}
# open_clip's own eval transform (torchvision on a PIL image: antialiased filters, torchvision's
# size and centre-crop arithmetic), reproduced without Pillow by a4d_edge/pilresize.py. The
# default for open_clip checkpoints (a4d_edge/backbone.py); the project's models keep OpenCV's.
PIL_INTERPOLATION = {"pil_bicubic": "bicubic", "pil_bilinear": "bilinear"}
RESIZE_MODES = ("shortest", "squash", "longest")
# The largest resize intermediate prepare() builds, in model inputs (size² pixels): with
# `shortest`, a crop of aspect ratio A is resized to size × A·size before its centre is cut.
MAX_INTERMEDIATE = 32

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Signatures of formats OpenCV would also decode; named only to say what a payload was.
_OTHER_MAGIC = ((b"BM", "bmp"), (b"II*\x00", "tiff"), (b"MM\x00*", "tiff"), (b"GIF8", "gif"),
                (b"\x00\x00\x00\x0cjP  ", "jp2"), (b"\xffO\xffQ", "j2k"), (b"P1", "pnm"), (b"P2", "pnm"),
                (b"P3", "pnm"), (b"P4", "pnm"), (b"P5", "pnm"), (b"P6", "pnm"), (b"P7", "pam"), (b"Pf", "pfm"),
                (b"PF", "pfm"), (b"#?RADIANCE", "hdr"), (b"#?RGBE", "hdr"), (b"v/1\x01", "exr"),
                (b"\x59\xa6\x6a\x95", "sunras"))
# JPEG markers: SOFn (n = 0..15 except DHT C4, JPG C8, DAC CC) carry the frame size.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_MAX_SEGMENTS = 256  # markers before the frame header; real files have a handful


@dataclass(frozen=True)
class PreprocessCfg:
    """Mirrors open_clip's ``PreprocessCfg`` fields that matter for inference."""

    size: int = 224
    mean: tuple[float, float, float] = OPENAI_MEAN
    std: tuple[float, float, float] = OPENAI_STD
    interpolation: str = "bicubic"
    resize_mode: str = "shortest"
    fill_color: int = 0

    def __post_init__(self):
        object.__setattr__(self, "mean", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "std", tuple(float(v) for v in self.std))
        if self.interpolation not in _INTERPOLATION and self.interpolation not in PIL_INTERPOLATION:
            raise UserInputError(f"interpolation {self.interpolation!r}; expected one of "
                                 f"{sorted(_INTERPOLATION) + sorted(PIL_INTERPOLATION)}")
        if self.resize_mode not in RESIZE_MODES:
            raise UserInputError(f"resize_mode {self.resize_mode!r}; expected one of {RESIZE_MODES}")
        if not (8 <= int(self.size) <= 4096):
            raise UserInputError(f"size {self.size} out of range")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise UserInputError("mean and std need 3 values, std > 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PreprocessCfg:
        known = {f for f in cls.__dataclass_fields__}
        kw: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
        return cls(**kw)


def clamp_box(box, width: int, height: int) -> tuple[int, int, int, int]:
    """Integer pixel box inside the image; raises if it is empty after clamping."""
    x0, y0, x1, y1 = (float(v) for v in box)
    # math, not numpy: per crop on the camera worker, where numpy's call cost on four scalars shows
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise UserInputError(f"box {box} has non-finite coordinates")
    ix0, iy0 = max(0, math.floor(x0)), max(0, math.floor(y0))
    ix1, iy1 = min(width, math.ceil(x1)), min(height, math.ceil(y1))
    if ix1 - ix0 < 2 or iy1 - iy0 < 2:
        raise UserInputError(f"box {list(box)} is empty or outside the {width}x{height} image")
    return ix0, iy0, ix1, iy1


def intermediate_pixels(width: int, height: int, cfg: PreprocessCfg) -> int:
    """Pixels of the largest image :func:`prepare` builds for a ``width`` × ``height`` crop."""
    s = int(cfg.size)
    if cfg.resize_mode != "shortest" or min(width, height) < 1:
        return s * s
    scale = s / min(width, height)
    return max(s, round(width * scale)) * max(s, round(height * scale))


def check_crop(width: int, height: int, cfg: PreprocessCfg, max_intermediate: float = MAX_INTERMEDIATE) -> None:
    """Raise ``InputRejected(InputKind.CROP_TOO_ELONGATED)`` if preparing this crop would build more
    than ``max_intermediate`` model inputs of pixels (``shortest`` resize of a thin crop).

    Refused rather than cropped in source coordinates first: OpenCV's resize coefficients
    depend on the absolute output offset, so a pre-cut crop differs from the full resize in
    the last bit, and the runtime must see exactly the pixels training saw.
    """
    n = intermediate_pixels(width, height, cfg)
    if n > max_intermediate * cfg.size * cfg.size:
        raise InputRejected(InputKind.CROP_TOO_ELONGATED,
                            f"a {width}x{height} crop would be resized through {n} pixels "
                            f"(over {max_intermediate:g} x {cfg.size}² ; aspect ratio "
                            f"{max(width, height) / max(1, min(width, height)):.0f}:1)")


def prepare(image: np.ndarray, cfg: PreprocessCfg, box=None, max_intermediate: float = MAX_INTERMEDIATE) -> np.ndarray:
    """RGB uint8 ``[h, w, 3]`` (optionally a box of it) → uint8 ``[size, size, 3]``.

    Raises :class:`InputRejected` (``crop_too_elongated``) instead of building an
    intermediate over ``max_intermediate`` model inputs (:func:`check_crop`).
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise UserInputError(f"expected an RGB uint8 image [h, w, 3], got {image.dtype} {image.shape}")
    if box is not None:
        x0, y0, x1, y1 = clamp_box(box, image.shape[1], image.shape[0])
        image = image[y0:y1, x0:x1]
    h, w = image.shape[:2]
    check_crop(w, h, cfg, max_intermediate)
    if cfg.interpolation in PIL_INTERPOLATION:
        return resize_like_open_clip(image, cfg)
    s = int(cfg.size)
    interp = _INTERPOLATION[cfg.interpolation]
    if cfg.resize_mode == "squash":
        out = cv2.resize(image, (s, s), interpolation=interp)
    elif cfg.resize_mode == "shortest":
        scale = s / min(h, w)
        nw, nh = max(s, round(w * scale)), max(s, round(h * scale))
        resized = cv2.resize(image, (nw, nh), interpolation=interp)
        top, left = (nh - s) // 2, (nw - s) // 2
        out = resized[top:top + s, left:left + s]
    else:  # longest: fit inside, pad with fill colour
        scale = s / max(h, w)
        nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
        resized = cv2.resize(image, (nw, nh), interpolation=interp)
        out = np.full((s, s, 3), cfg.fill_color, np.uint8)
        top, left = (s - nh) // 2, (s - nw) // 2
        out[top:top + nh, left:left + nw] = resized
    return np.ascontiguousarray(out)


def resize_like_open_clip(image: np.ndarray, cfg: PreprocessCfg) -> np.ndarray:
    """open_clip's eval geometry on an RGB uint8 crop, with Pillow's antialiased filter.

    ``shortest``: ``Resize(size)`` (short side to size, long side truncated as torchvision
    does) + ``CenterCrop`` (offset ``int(round(d / 2))``); ``squash``: ``Resize((size,
    size))``; ``longest``: ``ResizeKeepRatio(longest=1)`` + ``CenterCropOrPad(fill)``.
    Only the rows and columns the crop keeps are resampled.
    """
    from . import pilresize

    name = PIL_INTERPOLATION[cfg.interpolation]
    h, w = image.shape[:2]
    s = int(cfg.size)
    if cfg.resize_mode == "squash":
        return image.copy() if (h, w) == (s, s) else pilresize.resize(image, s, s, name)
    if cfg.resize_mode == "shortest":
        if w <= h:
            nw, nh = s, int(s * h / w)
        else:
            nw, nh = int(s * w / h), s
        top, left = int(round((nh - s) / 2.0)), int(round((nw - s) / 2.0))
        if (nh, nw) == (h, w):
            return np.ascontiguousarray(image[top:top + s, left:left + s])
        return pilresize.resize(image, nw, nh, name, keep_cols=(left, left + s), keep_rows=(top, top + s))
    ratio = max(h / s, w / s)  # ResizeKeepRatio with longest=1
    nh, nw = max(1, round(h / ratio)), max(1, round(w / ratio))
    resized = image if (nh, nw) == (h, w) else pilresize.resize(image, nw, nh, name)
    out = np.full((s, s, 3), cfg.fill_color, np.uint8)
    top, left = (s - nh) // 2, (s - nw) // 2
    out[top:top + nh, left:left + nw] = resized
    return out


def normalize(batch_uint8: np.ndarray, cfg: PreprocessCfg) -> np.ndarray:
    """uint8 NHWC → float32 NCHW, mean/std: the reference for what the graph does first."""
    x = batch_uint8.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(cfg.mean, np.float32)) / np.asarray(cfg.std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


@dataclass(frozen=True)
class ImageHeader:
    """What a JPEG frame header (SOF) or PNG IHDR says, read without decoding."""

    format: str  # "jpeg" | "png"
    width: int
    height: int
    bit_depth: int  # JPEG sample precision / PNG bit depth
    scan_offset: int = 0  # JPEG: where the first scan (SOS) starts; 0 for PNG


def sniff(data: bytes) -> str | None:
    """``"jpeg"``, ``"png"``, another format's name (``"bmp"``, ``"tiff"``, ...) or None, from magic bytes."""
    if data[:3] == JPEG_MAGIC:
        return "jpeg"
    if data[:8] == PNG_MAGIC:
        return "png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[4:12] in (b"ftypavif", b"ftypavis", b"ftypheic"):
        return "avif"
    for magic, name in _OTHER_MAGIC:
        if data[: len(magic)] == magic:
            return name
    return None


def read_header(data: bytes, expect: str | None = None) -> ImageHeader:
    """The size of a JPEG (first SOF) or PNG (IHDR), from the first bytes only.

    ``expect`` (``"jpeg"``/``"png"``) is the declared format: a payload that is not that
    format is ``unknown_encoding`` (nothing else is decoded); without it the magic bytes
    decide. A header that cannot be read is ``bad_image``.
    """
    fmt = sniff(data)
    if expect is not None and fmt != expect:
        raise InputRejected(InputKind.UNKNOWN_ENCODING, f"declared {expect}, but the payload is "
                            f"{fmt or 'no known format'} ({len(data)} bytes starting {bytes(data[:8]).hex()})")
    if fmt == "png":
        return _png_header(data)
    if fmt == "jpeg":
        return _jpeg_header(data)
    raise InputRejected(InputKind.UNKNOWN_ENCODING, f"{fmt or 'unknown'} payload; only JPEG and PNG are decoded")


def _png_header(data: bytes) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR" or int.from_bytes(data[8:12], "big") != 13:
        raise InputRejected(InputKind.BAD_IMAGE, f"PNG of {len(data)} bytes without a valid IHDR chunk")
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    depth = data[24]
    if w < 1 or h < 1:
        raise InputRejected(InputKind.BAD_IMAGE, f"PNG header says {w}x{h}")
    return ImageHeader("png", w, h, depth)


def _jpeg_header(data: bytes) -> ImageHeader:
    """Walk the marker segments up to the first SOF (bounded; entropy data is never read)."""
    pos, n = 2, 0
    size: tuple[int, int, int] | None = None
    while pos + 4 <= len(data) and n < _MAX_SEGMENTS:
        if data[pos] != 0xFF:
            raise InputRejected(InputKind.BAD_IMAGE, f"JPEG: no marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # TEM, RSTn, SOI: no length
            pos += 2
            n += 1
            continue
        if marker == 0xD9:
            break
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2:
            raise InputRejected(InputKind.BAD_IMAGE, f"JPEG: segment of length {length} at byte {pos}")
        if marker in _SOF and size is None:
            if length < 8 or pos + 2 + length > len(data):
                raise InputRejected(InputKind.BAD_IMAGE, "JPEG: truncated frame header")
            precision = data[pos + 4]
            h = int.from_bytes(data[pos + 5:pos + 7], "big")
            w = int.from_bytes(data[pos + 7:pos + 9], "big")
            if w < 1 or h < 1:
                raise InputRejected(InputKind.BAD_IMAGE, f"JPEG frame header says {w}x{h}")
            size = (w, h, precision)
        elif marker == 0xDA:  # start of scan: the frame header must have come first
            if size is None:
                break
            return ImageHeader("jpeg", size[0], size[1], size[2], scan_offset=pos)
        pos += 2 + length
        n += 1
    raise InputRejected(InputKind.BAD_IMAGE, f"JPEG of {len(data)} bytes: no frame header and scan in its first "
                        f"{_MAX_SEGMENTS} segments")


def decode_image(data: bytes, expect: str | None = None, header: ImageHeader | None = None) -> np.ndarray:
    """JPEG/PNG bytes → RGB uint8; raises :class:`InputRejected` whose ``kind`` says what was wrong.

    With ``expect`` (the declared format) any other format is ``unknown_encoding``; without
    it, only JPEG and PNG magic bytes are decoded (OpenCV would decode BMP, TIFF, WebP, ...).
    A JPEG with no end-of-image marker after its scan is ``bad_image`` (truncated); bytes
    after that marker are ignored. ``header``: this payload's :func:`read_header`, when the
    caller has read it already.
    """
    if not data:
        raise InputRejected(InputKind.BAD_IMAGE, "empty image payload")
    header = read_header(data, expect) if header is None else header
    if header.format == "jpeg" and data.find(b"\xff\xd9", header.scan_offset) < 0:
        raise InputRejected(InputKind.BAD_IMAGE, f"truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    if header.format == "png" and data.find(b"IEND", 33) < 0:
        raise InputRejected(InputKind.BAD_IMAGE, f"truncated PNG ({len(data)} bytes, no IEND chunk)")
    if header.bit_depth > 8:
        raise InputRejected(InputKind.BAD_DEPTH, f"{header.format} with {header.bit_depth}-bit samples; "
                            "only 8-bit images are accepted")
    arr = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputRejected(InputKind.BAD_IMAGE, f"could not decode {len(data)} bytes as {header.format}")
    if img.dtype != np.uint8:
        raise InputRejected(InputKind.BAD_DEPTH, f"image has {img.dtype} samples; only 8-bit images are accepted")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise InputRejected(InputKind.BAD_IMAGE, f"image has {img.shape[2]} channels")


def load_image(path) -> np.ndarray:
    with open(path, "rb") as f:
        return decode_image(f.read())
