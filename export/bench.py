"""``a4d-edge bench export``: torch eager vs onnxruntime fp32 (vs int8), batch 1 and 8.

All K affordances are included on both sides (torch computes the same head). Figures
come from one interleaved run and are printed with their ratio to torch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .timing import interleaved


def torch_pipeline(bb, axes):
    """uint8 batch → λ for every axis, in torch eager: what a torch robot process would run."""
    import torch

    pos = torch.from_numpy(axes.axis_pos)
    neg = torch.from_numpy(axes.axis_neg)
    u = pos - neg
    uu = (u * u).sum(1)
    off = (neg * u).sum(1)
    mean = torch.tensor(bb.preprocess.mean).view(1, 3, 1, 1)
    std = torch.tensor(bb.preprocess.std).view(1, 3, 1, 1)
    model = bb.model.eval()

    def run(images: np.ndarray):
        with torch.inference_mode():
            x = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
            x = (x - mean) / std
            z = torch.nn.functional.normalize(model.encode_image(x), dim=-1)
            return ((z @ u.T - off) / uu).numpy()

    return run


def bench_export(bb, axes, tables, graphs: dict[str, bytes], threads: int = 2, repeats: int = 20,
                 batches=(1, 8), seed: int = 0) -> list[dict]:
    import torch

    from a4d_edge.runtime.engine import Head, InferenceEngine

    torch.set_num_threads(threads)
    engines = {k: InferenceEngine(b, threads=threads) for k, b in graphs.items()}
    head = Head(axes, tables)
    tp = torch_pipeline(bb, axes)
    rows = []
    rng = np.random.default_rng(seed)
    s = bb.preprocess.size
    for n in batches:
        images = rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8)
        fns: dict[str, Callable[..., Any]] = {"torch eager fp32": lambda images=images: tp(images)}
        for k, e in engines.items():
            fns[f"ORT {k}"] = lambda e=e, images=images: e.run(images, head, 0.1)
        res = interleaved(fns, repeats=repeats)
        base = res["torch eager fp32"]["median_ms"]
        for name, r in res.items():
            rows.append({"arch": bb.spec.arch, "batch": n, "backend": name, "threads": threads, "K": axes.k, **r,
                         "speedup_vs_torch": base / r["median_ms"]})
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'arch':<16} {'batch':>5} {'backend':<18} {'thr':>3} {'K':>3} {'median ms':>10} {'p90 ms':>8} "
            f"{'× torch':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['arch']:<16} {r['batch']:>5} {r['backend']:<18} {r['threads']:>3} {r['K']:>3} "
                     f"{r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} {r['speedup_vs_torch']:>8.2f}")
    return "\n".join(lines)
