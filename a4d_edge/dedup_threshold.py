"""Same-object vs different-object embedding cosines, and the dedup threshold they validate (numpy only).

The runtime drops a forwarded crop as a duplicate by embedding cosine only with a threshold
measured on the model (``a4d.dedup_cosine`` in the graph's metadata; :mod:`a4d_edge.runtime.forward`). The
export measures it on crops whose ``object_id`` is known (export/dedup.py; views of one
object are same-object pairs, every other pair a different-object pair): the threshold is
the smallest cosine that at most ``max_pair_rate`` (1 %) of the different-object pairs
reach. The report says which share of same-object pairs it still catches, and how often a
crop would be absorbed by a window of ``window`` crops of other objects (the per-pair rate
compounds over a window; 20 = the default uncertain budget, 2/s, over the default 10 s
window). Too few pairs, or an embedding whose different objects are so alike that no
cosine ≤ 1 keeps 99 % of them apart, give no threshold: embedding dedup stays off.
``a4d-edge bench dedup`` uses the same functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

MAX_PAIR_RATE = 0.01
MIN_DIFFERENT_PAIRS = 100  # 1 % of fewer pairs is not a measurement
MIN_SAME_PAIRS = 10
OLD_RULE = 0.97  # the runtime's former fixed threshold, reported for comparison


def pair_cosines(embeddings: np.ndarray, object_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(same-object, different-object) cosines over every pair of crops, in float32 like the runtime."""
    e = np.asarray(embeddings, np.float32)
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), np.float32(1e-12))
    cos = e @ e.T
    iu = np.triu_indices(len(e), k=1)
    ids = np.asarray(object_ids)
    same = ids[iu[0]] == ids[iu[1]]
    vals = cos[iu]
    return vals[same], vals[~same]


def summary(x: np.ndarray) -> dict[str, float | int]:
    if x.size == 0:
        return {"n": 0}
    q = np.percentile(x, [1, 5, 50, 95, 99])
    return {"n": int(x.size), "mean": round(float(x.mean()), 6), "min": round(float(x.min()), 6),
            "p01": round(float(q[0]), 6), "p05": round(float(q[1]), 6), "p50": round(float(q[2]), 6),
            "p95": round(float(q[3]), 6), "p99": round(float(q[4]), 6), "max": round(float(x.max()), 6)}


def choose_threshold(different: np.ndarray, max_pair_rate: float = MAX_PAIR_RATE) -> float | None:
    """The smallest cosine (rounded up to 1e-6) that at most ``max_pair_rate`` of ``different`` reach;
    None when only a cosine of 1 would (no threshold separates those objects)."""
    d = np.sort(np.asarray(different, np.float32))[::-1]
    k = int(math.floor(max_pair_rate * d.size))  # pairs allowed at or above the threshold
    if k >= d.size:
        return None
    t = math.ceil(float(np.nextafter(d[k], np.float32(np.inf))) * 1e6) / 1e6
    # 1.0 separates nothing (unit vectors reach it by rounding); re-checked after the rounding up
    if t >= 1.0 or int(np.sum(d >= np.float32(t))) > k:
        return None
    return t


def window_merge_rate(embeddings: np.ndarray, object_ids: Sequence[str], threshold: float, window: int,
                      seed: int = 0) -> float | None:
    """Share of crops that a window of ``window`` crops of other objects (drawn at random) would absorb."""
    e = np.asarray(embeddings, np.float32)
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), np.float32(1e-12))
    ids = np.asarray(object_ids)
    rng = np.random.default_rng(seed)
    merged = tried = 0
    for i in range(len(e)):
        others = np.flatnonzero(ids != ids[i])
        if others.size < window:
            continue
        w = rng.choice(others, size=window, replace=False)
        tried += 1
        merged += int(float(np.max(e[w] @ e[i])) >= threshold)
    return merged / tried if tried else None


def measure(embeddings: np.ndarray, object_ids: Sequence[str], max_pair_rate: float = MAX_PAIR_RATE,
            window: int = 20) -> dict[str, Any]:
    """The distributions, the threshold (``None`` with ``why`` when none is stored) and what it does."""
    same, diff = pair_cosines(embeddings, object_ids)
    rep: dict[str, Any] = {"crops": len(object_ids), "objects": len(set(object_ids)), "max_pair_rate": max_pair_rate,
                 "same_object": summary(same), "different_object": summary(diff),
                 "old_rule": {"threshold": OLD_RULE, "different_pairs_merged": _share(diff, OLD_RULE),
                              "same_pairs_caught": _share(same, OLD_RULE)},
                 "threshold": None}
    if diff.size < MIN_DIFFERENT_PAIRS or same.size < MIN_SAME_PAIRS:
        rep["why"] = (f"{same.size} same-object and {diff.size} different-object pairs: need at least "
                      f"{MIN_SAME_PAIRS} and {MIN_DIFFERENT_PAIRS} (objects with several views)")
        return rep
    t = choose_threshold(diff, max_pair_rate)
    if t is None:
        rep["why"] = (f"more than {max_pair_rate:.0%} of different-object pairs are identical: "
                      "no cosine ≤ 1 separates them")
        return rep
    rep.update(threshold=t, different_pairs_merged=_share(diff, t), same_pairs_caught=_share(same, t),
               window=window, window_merge_rate=window_merge_rate(embeddings, object_ids, t, window))
    return rep


def _share(x: np.ndarray, t: float) -> float | None:
    return round(float(np.mean(x >= np.float32(t))), 6) if x.size else None
