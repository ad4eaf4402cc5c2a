"""Latency side by side in one run (the box is noisy), in alternating blocks.

Backends alternate in blocks of calls rather than call by call, with a pause between
blocks: a thread pool that spins after its work (torch's OpenMP, onnxruntime's intra-op
pool) would otherwise steal the cores from the next backend and penalise whichever runs
second. Measured here: interleaving call by call made ORT's ViT-B-32 int8 look 2× slower.

``clock="cpu"`` times the process's CPU seconds instead of the wall clock: on a shared,
overloaded machine a single-threaded run's CPU time is its latency without the time it
spent preempted (docs/performance.md). It is only a latency with one thread per backend.
"""

from __future__ import annotations

import time

import numpy as np


def interleaved(fns: dict, warmup: int = 3, repeats: int = 20, block: int = 5, settle_s: float = 0.5,
                max_seconds: float = 240.0, clock: str = "wall") -> dict[str, dict]:
    """``repeats`` timed calls per fn, in alternating blocks of ``block``; median and p90 ms."""
    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be wall or cpu, got {clock!r}")
    now = time.perf_counter if clock == "wall" else time.process_time
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    t_end = time.monotonic() + max_seconds
    while min(len(v) for v in times.values()) < repeats and time.monotonic() < t_end:
        for k, fn in fns.items():
            time.sleep(settle_s)  # let the previous backend's spinning threads go to sleep
            fn()
            for _ in range(min(block, repeats - len(times[k]))):
                t0 = now()
                fn()
                times[k].append((now() - t0) * 1e3)
    return {k: {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)), "n": len(v)}
            for k, v in times.items() if v}
