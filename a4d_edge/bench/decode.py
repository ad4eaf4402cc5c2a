"""``a4d-edge bench decode``: JPEG decode at full vs reduced scale on world-like frames, in process.

Decode + prepare of world-like frames (object renders pasted on a table, their boxes as
ROIs) through the runtime's own intake, at full scale and at the reduced scale the ROIs
allow; and whether the model's decisions change between the two. Figures only.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .fixtures import pct, resolve_model, textured_frame, two_columns

WORLD_IMAGES = Path("build") / "default" / "data" / "images"


def world_like_frames(n: int, width: int, height: int, images: Path | None, seed: int = 0,
                      objects: int = 3, min_side: int = 200) -> list[tuple[np.ndarray, list[list[int]]]]:
    """Frames of ``objects`` object renders each, pasted at a short side of ``min_side``–1.4×
    that on a table-like background; their boxes are the ROIs. Without renders: synthetic blocks."""
    rng = np.random.default_rng(seed)
    files = sorted(images.glob("*.png")) if images is not None and images.is_dir() else []
    out = []
    for _ in range(n):
        yy, xx = np.mgrid[0:height, 0:width]
        canvas = np.stack([90 + xx * 60 // width, 80 + yy * 50 // height, np.full_like(xx, 70)],
                          axis=-1).astype(np.uint8)
        boxes: list[list[int]] = []
        for j in range(objects):
            raw = cv2.imread(str(files[int(rng.integers(len(files)))])) if files else None
            if raw is not None:
                obj = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
            else:
                obj = textured_frame(160, 128, seed=int(rng.integers(1 << 30)))
            oh, ow = obj.shape[:2]
            side = int(rng.integers(min_side, int(min_side * 1.4)))
            f = side / min(oh, ow)
            nw, nh = min(width // objects, round(ow * f)), min(height, round(oh * f))
            obj = cv2.resize(obj, (nw, nh), interpolation=cv2.INTER_CUBIC)
            x0 = j * (width // objects) + int(rng.integers(0, max(1, width // objects - nw + 1)))
            y0 = int(rng.integers(0, max(1, height - nh + 1)))
            canvas[y0:y0 + nh, x0:x0 + nw] = obj
            boxes.append([x0, y0, x0 + nw, y0 + nh])
        out.append((canvas, boxes))
    return out


def run_decode_bench(model: Path, *, frames: int = 40, width: int = 1280, height: int = 720, repeats: int = 5,
                     images: Path | None = WORLD_IMAGES, min_side: int = 200, threads: int = 0,
                     backend: str = "onnxruntime") -> dict[str, Any]:
    """Decode + prepare of world-like JPEG frames, full vs the reduced scale the ROIs allow, and
    whether the model's decisions (``state`` per affordance) change between the two."""
    from a4d_edge import method
    from a4d_edge.preprocess import prepare
    from a4d_edge.runtime.engine import InferenceEngine
    from a4d_edge.runtime.intake import FrameLimits, frame_from_sample
    from a4d_edge.runtime.rois import reduced_scale

    engine = InferenceEngine(model, threads=threads, backend=backend)
    pcfg = engine.info.preprocess
    tau = engine.info.tau_default
    scenes = world_like_frames(frames, width, height, images, min_side=min_side)
    lim = FrameLimits()
    full_dec, red_dec, full_prep, red_prep = [], [], [], []
    flips = decisions = 0
    max_dprob = 0.0
    scales: dict[int, int] = {}
    for img, boxes in scenes:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpeg = buf.tobytes()
        scale = reduced_scale(boxes, int(pcfg.size))
        scales[scale] = scales.get(scale, 0) + 1

        def fixed(_seq: int | None, _w: int, _h: int, f: int = scale) -> int:
            return f
        for _ in range(repeats):  # alternate the two paths so drift hits both
            t0 = time.perf_counter()
            fr = frame_from_sample("c", jpeg, "image/jpeg", None, lim)
            t1 = time.perf_counter()
            bf = np.stack([prepare(fr.image, pcfg, b) for b in boxes])
            t2 = time.perf_counter()
            rr = frame_from_sample("c", jpeg, "image/jpeg", None, lim, choose_scale=fixed)
            t3 = time.perf_counter()
            br = np.stack([prepare(rr.image, pcfg, rr.in_image(b)) for b in boxes])
            t4 = time.perf_counter()
            full_dec.append((t1 - t0) * 1e3)
            full_prep.append((t2 - t1) * 1e3)
            red_dec.append((t3 - t2) * 1e3)
            red_prep.append((t4 - t3) * 1e3)
        of, orr = engine.run(bf), engine.run(br)
        sf, sr = method.state(of["prob"], tau), method.state(orr["prob"], tau)
        flips += int(np.sum(sf != sr))
        decisions += int(sf.size)
        max_dprob = max(max_dprob, float(np.max(np.abs(of["prob"] - orr["prob"]))))
    dec_f, dec_r, prep_f, prep_r = (pct(x, 50) for x in (full_dec, red_dec, full_prep, red_prep))
    return {
        "model": str(model), "input_px": int(pcfg.size), "frame": f"{width}x{height} JPEG q90",
        "frames": frames, "rois_per_frame": len(scenes[0][1]), "roi_min_side_px": min_side,
        "images": str(images) if images is not None and images.is_dir() else "synthetic",
        "scales": {str(k): v for k, v in sorted(scales.items())},
        "decode_full_p50_ms": dec_f, "decode_reduced_p50_ms": dec_r,
        "prepare_full_p50_ms": prep_f, "prepare_reduced_p50_ms": prep_r,
        "decode_ratio": dec_f / dec_r, "decode_prepare_ratio": (dec_f + prep_f) / (dec_r + prep_r),
        "decision_flips": flips, "decisions": decisions, "max_abs_dprob": max_dprob,
    }


def format_decode_table(r: dict[str, Any]) -> str:
    rows = [
        ("model / input", f'{r["model"]} / {r["input_px"]} px'),
        ("frames", f'{r["frames"]} x {r["frame"]}, {r["rois_per_frame"]} ROIs (short side ≥ {r["roi_min_side_px"]} px)'
                   f' from {r["images"]}'),
        ("decode scale chosen (scale: frames)", ", ".join(f"1/{k}: {v}" for k, v in r["scales"].items())),
        ("decode       full / reduced  p50", f'{r["decode_full_p50_ms"]:.2f} / {r["decode_reduced_p50_ms"]:.2f} ms'
                                             f' ({r["decode_ratio"]:.2f}x)'),
        ("prepare      full / reduced  p50", f'{r["prepare_full_p50_ms"]:.2f} / {r["prepare_reduced_p50_ms"]:.2f} ms'),
        ("decode+prepare ratio", f'{r["decode_prepare_ratio"]:.2f}x'),
        ("decision flips (state per affordance)", f'{r["decision_flips"]} / {r["decisions"]}'),
        ("max |Δη|", f'{r["max_abs_dprob"]:.4f}'),
    ]
    return two_columns(rows)


def main_decode(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    images = Path(args.images) if args.images else WORLD_IMAGES
    r = run_decode_bench(model, frames=args.frames, width=args.width, height=args.height, images=images,
                         min_side=args.min_side, threads=args.threads, backend=args.backend)
    print(format_decode_table(r))
    if args.json:
        print(json.dumps(r, indent=2))
    return 0
