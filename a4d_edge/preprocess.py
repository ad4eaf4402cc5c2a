"""Crop-and-resize shared by training, export verification and the runtime.

Only the geometry happens here (decode, crop, resize to the model's input size, uint8
RGB); dtype cast, mean/std and layout happen inside the fused graph. Training images go
through this same function, so the runtime sees exactly the pixels the model learnt from
(preprocessing drift flips decisions: docs/design.md §2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from .errors import InputRejected, UserInputError

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)

_INTERPOLATION = {"bicubic": cv2.INTER_CUBIC, "bilinear": cv2.INTER_LINEAR, "area": cv2.INTER_AREA,
                  "nearest": cv2.INTER_NEAREST}
RESIZE_MODES = ("shortest", "squash", "longest")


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
        if self.interpolation not in _INTERPOLATION:
            raise UserInputError(f"interpolation {self.interpolation!r}; expected one of {sorted(_INTERPOLATION)}")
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
    if not all(np.isfinite([x0, y0, x1, y1])):
        raise UserInputError(f"box {box} has non-finite coordinates")
    ix0, iy0 = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
    ix1, iy1 = min(width, int(np.ceil(x1))), min(height, int(np.ceil(y1)))
    if ix1 - ix0 < 2 or iy1 - iy0 < 2:
        raise UserInputError(f"box {list(box)} is empty or outside the {width}x{height} image")
    return ix0, iy0, ix1, iy1


def prepare(image: np.ndarray, cfg: PreprocessCfg, box=None) -> np.ndarray:
    """RGB uint8 ``[h, w, 3]`` (optionally a box of it) → uint8 ``[size, size, 3]``."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise UserInputError(f"expected an RGB uint8 image [h, w, 3], got {image.dtype} {image.shape}")
    if box is not None:
        x0, y0, x1, y1 = clamp_box(box, image.shape[1], image.shape[0])
        image = image[y0:y1, x0:x1]
    h, w = image.shape[:2]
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


def normalize(batch_uint8: np.ndarray, cfg: PreprocessCfg) -> np.ndarray:
    """uint8 NHWC → float32 NCHW, mean/std: the reference for what the graph does first."""
    x = batch_uint8.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(cfg.mean, np.float32)) / np.asarray(cfg.std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def decode_image(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes → RGB uint8; raises :class:`InputRejected` whose ``kind`` says what was wrong."""
    if not data:
        raise InputRejected("bad_image", "empty image payload")
    arr = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputRejected("bad_image", f"could not decode {len(data)} bytes as JPEG/PNG")
    if img.dtype != np.uint8:
        raise InputRejected("bad_depth", f"image has {img.dtype} samples; only 8-bit images are accepted")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise InputRejected("bad_image", f"image has {img.shape[2]} channels")


def load_image(path) -> np.ndarray:
    with open(path, "rb") as f:
        return decode_image(f.read())
