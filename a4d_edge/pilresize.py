"""Pillow's antialiased resampling in numpy, bit for bit, without Pillow.

Why: open_clip preprocesses with torchvision on a PIL image, i.e. ``PIL.Image.resize``
with an antialiased bicubic (or bilinear) filter, whose support widens with the
downscale factor. OpenCV's ``INTER_CUBIC`` does not widen its support, so downscaled
frames alias and a checkpoint trained on open_clip's pixels sees other pixels here
(docs/design.md §2). The robot's install has no Pillow, so this module reproduces
Pillow's ``ImagingResample`` for 8-bit images: per-output-pixel filter weights in
double, normalised, rounded to 22-bit fixed point, a horizontal then a vertical pass
with an 8-bit intermediate, and the same rounding and clipping
(``tests/core/test_open_clip_preprocess.py`` compares it with Pillow on many sizes).
Upstream Pillow always runs the horizontal pass first; the Pillow 13.0.0 build on the
development machine runs the vertical one first for some size pairs (not for a 640×480
frame to 224 px), so there one-call results differ from this by rounding.

Also here: the output sizes and centre-crop offsets torchvision and open_clip compute
for their eval transform (``Resize`` + ``CenterCrop``, ``ResizeKeepRatio`` +
``CenterCropOrPad``), so a whole crop matches open_clip's pixels, not only the filter.
"""

from __future__ import annotations

import math

import numpy as np

PRECISION_BITS = 32 - 8 - 2  # Pillow's fixed-point precision for 8-bit images
FILTERS = ("bicubic", "bilinear")
_SUPPORT = {"bicubic": 2.0, "bilinear": 1.0}


def _filter(name: str, x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    if name == "bilinear":
        return np.where(x < 1.0, 1.0 - x, 0.0)
    a = -0.5
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    far = (((x - 5) * x + 8) * x - 4) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def coefficients(in_size: int, out_size: int, name: str = "bicubic") -> tuple[np.ndarray, np.ndarray]:
    """(first input index [out], fixed-point weights [out, taps]) of one axis, as Pillow computes them.

    Taps past an output pixel's support have weight 0, so every row can be applied with
    the same number of taps (indices are clamped into the image; their weight is 0).
    """
    if name not in _SUPPORT:
        raise ValueError(f"filter {name!r}; expected one of {FILTERS}")
    scale = float(in_size) / out_size
    filterscale = max(scale, 1.0)
    support = _SUPPORT[name] * filterscale
    ksize = int(math.ceil(support)) * 2 + 1
    xx = np.arange(out_size, dtype=np.float64)
    center = (xx + 0.5) * scale
    xmin = np.maximum((center - support + 0.5).astype(np.int64), 0)  # C's (int) truncates; clamped at 0 anyway
    xmax = np.minimum((center + support + 0.5).astype(np.int64), in_size) - xmin
    taps = np.arange(ksize)
    valid = taps[None, :] < xmax[:, None]
    arg = ((taps[None, :] + xmin[:, None]).astype(np.float64) - center[:, None] + 0.5) * (1.0 / filterscale)
    w = np.where(valid, _filter(name, arg), 0.0)
    # Pillow sums the weights in tap order and divides each by the sum (unless it is 0)
    ww = np.zeros(out_size, np.float64)
    for t in range(ksize):
        ww = ww + w[:, t]
    w = np.where(ww[:, None] != 0.0, w / np.where(ww != 0.0, ww, 1.0)[:, None], w)
    one = float(1 << PRECISION_BITS)
    fixed = np.where(w < 0, np.trunc(-0.5 + w * one), np.trunc(0.5 + w * one)).astype(np.int64)
    return xmin, fixed


def _clip8(acc: np.ndarray) -> np.ndarray:
    """Pillow's clip8: the fixed-point sum shifted down (an arithmetic shift floors), clipped to 0..255."""
    return np.clip(acc >> PRECISION_BITS, 0, 255).astype(np.uint8)


def _pass(img: np.ndarray, axis: int, xmin: np.ndarray, k: np.ndarray) -> np.ndarray:
    """One separable pass along ``axis`` (1 = columns, 0 = rows) of a uint8 [H, W, C] image.

    int32 is exact here: |Σ pixel·k| < 255 · 1.2 · 2²² < 2³¹ for these filters.
    """
    n_in = img.shape[axis]
    idx = np.minimum(xmin[:, None] + np.arange(k.shape[1])[None, :], n_in - 1)  # [out, taps]; extra taps weigh 0
    kk = k.astype(np.int32)
    if axis == 1:
        acc = np.einsum("yjtc,jt->yjc", img[:, idx, :].astype(np.int32), kk)
    else:
        acc = np.einsum("jtxc,jt->jxc", img[idx, :, :].astype(np.int32), kk)
    return _clip8(acc + np.int32(1 << (PRECISION_BITS - 1)))


def resize(img: np.ndarray, width: int, height: int, name: str = "bicubic",
           keep_cols: tuple[int, int] | None = None, keep_rows: tuple[int, int] | None = None) -> np.ndarray:
    """``PIL.Image.fromarray(img).resize((width, height), filter)`` for uint8 [H, W, C].

    ``keep_cols`` / ``keep_rows`` (start, stop) return only that window of the result,
    computed alone (each output pixel depends only on its own weights), which is what a
    centre crop after the resize needs.
    """
    if img.dtype != np.uint8 or img.ndim != 3:
        raise ValueError(f"expected a uint8 [H, W, C] image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    if width < 1 or height < 1:
        raise ValueError(f"output size {width}x{height} must be at least 1x1")
    c0, c1 = keep_cols or (0, width)
    r0, r1 = keep_rows or (0, height)
    out = img
    if width != w:  # Pillow's need_horizontal (the box is the whole image)
        xmin, k = coefficients(w, width, name)
        ymin, kv = coefficients(h, height, name) if height != h else (np.arange(h), None)
        # only the source rows the vertical pass will read (Pillow's ybox)
        rows = np.arange(h) if kv is None else np.arange(ymin[r0:r1].min(), min(h, (ymin[r0:r1] + kv.shape[1]).max()))
        out = _pass(img[rows], 1, xmin[c0:c1], k[c0:c1])
        row_offset = int(rows[0])
    else:
        out = img[:, c0:c1]
        row_offset = 0
    if height != h:
        ymin, kv = coefficients(h, height, name)
        out = _pass(out, 0, ymin[r0:r1] - row_offset, kv[r0:r1])
    else:  # no vertical pass: every row was kept (row_offset is 0)
        out = out[r0:r1]
    return np.ascontiguousarray(out)
