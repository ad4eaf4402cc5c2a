"""Interleaved latency measurement: figures from one run, side by side (the box is noisy)."""

from __future__ import annotations

import time

import numpy as np


def interleaved(fns: dict, warmup: int = 3, repeats: int = 20, max_seconds: float = 120.0) -> dict[str, dict]:
    """Call each fn in turn, ``repeats`` rounds; median and p90 ms per fn."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    t_end = time.monotonic() + max_seconds
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
        if time.monotonic() > t_end:
            break
    return {k: {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)), "n": len(v)}
            for k, v in times.items()}
