"""``a4d-edge bench export``: torch eager vs every backend × precision candidate, per batch size.

All K affordances are included on both sides (torch computes the same head, on the
reparameterised tower, as the graph does). Figures come from one interleaved run per
batch size (export/timing.py) and are printed with their ratio to torch and to
onnxruntime fp32, next to how far each is from the machine's limit: GFLOPs per image,
achieved GFLOP/s, weight bytes read per inference, and the measured GEMM peak.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from .timing import interleaved

log = logging.getLogger(__name__)

TORCH = "torch eager fp32"


def torch_pipeline(bb, axes, reparameterize: bool = True) -> Callable[[np.ndarray], np.ndarray]:
    """uint8 batch → λ for every axis, in torch eager: what a torch robot process would run
    (the tower reparameterised, as the graph's is, so the ratio is fair)."""
    import torch

    from .reparam import reparameterized

    pos = torch.from_numpy(axes.axis_pos)
    neg = torch.from_numpy(axes.axis_neg)
    u = pos - neg
    uu = (u * u).sum(1)
    off = (neg * u).sum(1)
    mean = torch.tensor(bb.preprocess.mean).view(1, 3, 1, 1)
    std = torch.tensor(bb.preprocess.std).view(1, 3, 1, 1)
    visual = reparameterized(bb.model.visual.eval())[0] if reparameterize else bb.model.visual.eval()

    def run(images: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
            x = (x - mean) / std
            z = torch.nn.functional.normalize(visual(x), dim=-1)
            out: np.ndarray = ((z @ u.T - off) / uu).numpy()
            return out

    return run


def bench_export(engines: dict[str, Any], size: int, k: int, *, torch_fn: Callable[[np.ndarray], Any] | None = None,
                 arch: str = "", threads: int = 2, repeats: int = 20, batches: Sequence[int] = (1, 8), seed: int = 0,
                 tau: float = 0.1, gflops_per_image: float | None = None,
                 weight_bytes: dict[str, int] | None = None, clock: str = "wall") -> list[dict]:
    """One row per (batch, backend): median and p90 ms, ratios, GFLOP/s, ms per affordance per crop.

    The engines run their built-in head (K axes); random images are fine, only time is measured.
    """
    rows = []
    rng = np.random.default_rng(seed)
    for n in batches:
        images = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
        fns: dict[str, Callable[[], Any]] = {}
        if torch_fn is not None:
            fns[TORCH] = partial(torch_fn, images)
        for name, e in engines.items():
            fns[name] = partial(e.run, images, None, tau)
        res = interleaved(fns, repeats=repeats, clock=clock)
        base_torch = res[TORCH]["median_ms"] if TORCH in res else None
        base_ort = res["fp32"]["median_ms"] if "fp32" in res else None
        for name, r in res.items():
            ms = r["median_ms"]
            rows.append({
                "arch": arch, "batch": n, "backend": name, "threads": threads, "K": k, "clock": clock, **r,
                "speedup_vs_torch": base_torch / ms if base_torch else None,
                "speedup_vs_ort_fp32": base_ort / ms if base_ort else None,
                "ms_per_image": ms / n,
                "ms_per_affordance_per_crop": ms / (n * k),
                "gflops_per_image": gflops_per_image,
                "achieved_gflops_s": gflops_per_image * n / (ms / 1e3) if gflops_per_image else None,
                "weight_bytes": (weight_bytes or {}).get(name),
            })
    return rows


def _f(v: float | None, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def format_table(rows: list[dict]) -> str:
    head = (f"{'arch':<16} {'batch':>5} {'backend':<22} {'thr':>3} {'K':>3} {'median ms':>10} {'p90 ms':>8} "
            f"{'× torch':>8} {'× ORT32':>8} {'GFLOP/s':>8} {'ms/aff/crop':>11} {'weights MB':>10}")
    lines = [head, "-" * len(head)]
    for r in rows:
        wb = r.get("weight_bytes")
        lines.append(f"{r['arch']:<16} {r['batch']:>5} {r['backend']:<22} {r['threads']:>3} {r['K']:>3} "
                     f"{r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} {_f(r.get('speedup_vs_torch'), '.2f'):>8} "
                     f"{_f(r.get('speedup_vs_ort_fp32'), '.2f'):>8} {_f(r.get('achieved_gflops_s'), '.1f'):>8} "
                     f"{r['ms_per_affordance_per_crop']:>11.3f} {_f(wb / 1e6 if wb else None, '.1f'):>10}")
    return "\n".join(lines)


def format_peak(peak: dict[str, float]) -> str:
    parts = [f"{k} {v:.1f}" for k, v in peak.items() if k not in ("n", "threads")]
    return (f"GEMM peak here ({int(peak['n'])}³, {int(peak['threads'])} threads, GFLOP/s): " + ", ".join(parts))


def plot_latency(rows: list[dict], path: str | Path, title: str = "") -> None:
    """Latency against batch size, one line per backend (matplotlib, the train extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in dict.fromkeys(r["backend"] for r in rows):
        pts = sorted((r["batch"], r["median_ms"]) for r in rows if r["backend"] == name)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
    batches = sorted({r["batch"] for r in rows})
    ax.set_xscale("log", base=2)
    ax.set_xticks(batches, [str(b) for b in batches])
    ax.set_yscale("log")
    ax.set_xlabel("batch size (crops per run)")
    ax.set_ylabel("median latency per run, ms")
    ax.set_title(title or "latency vs batch size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
