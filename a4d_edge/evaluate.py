"""Accuracy and calibration per paper setting (A–D), measured through the fused graph.

This is the deployed path: onnxruntime on the graph the robot runs, fed the head of a
bundle, on the dataset's crops prepared exactly as the runtime prepares them. Each
accuracy carries its standard error clustered by object (crops of one object are not
independent), so two runs on different worlds can be compared within sampling error
(:func:`compare_settings`, ``a4d-edge eval --compare``). The full protocol of the paper
is ``a4d-edge eval report`` (``a4d_edge/evaluation/``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from .dataset import Dataset
from .method import expected_calibration_error
from .preprocess import load_image, prepare

# The letters of the paper's Table 1 (A4D, CoRL 2026 preprint); a4d_edge/dataset.py pins them to the splits.
SETTINGS = {"test_A": "A: seen classes × seen affordances", "test_B": "B: seen classes × unseen affordances",
            "test_C": "C: unseen classes × seen affordances", "test_D": "D: unseen classes × unseen affordances"}


@dataclass
class SplitResult:
    split: str
    n: int
    accuracy: float
    ece: float
    uncertain_rate: float
    accuracy_when_certain: float | None
    per_affordance: dict = field(default_factory=dict)
    se: float | None = None   # standard error of accuracy, clustered by object
    objects: int = 0


def graph_outputs(engine, head, ds: Dataset, images, tau: float | None = None, batch: int = 32) -> dict[str, dict]:
    """Every graph output per image path (one row each), for the images asked."""
    tau = engine.info.tau_default if tau is None else tau
    images = sorted(set(images))
    out: dict[str, dict] = {}
    for i in range(0, len(images), batch):
        part = images[i:i + batch]
        crops = np.stack([prepare(load_image(ds.root / im), engine.info.preprocess) for im in part])
        res = engine.run(crops, head, tau)
        for j, im in enumerate(part):
            out[im] = {k: v[j] for k, v in res.items()}
    return out


def clustered_se(correct: np.ndarray, clusters) -> float | None:
    """Cluster-robust standard error of a mean of 0/1 outcomes (clusters: object ids)."""
    n = int(correct.size)
    _, inv = np.unique(np.asarray(clusters, dtype=str), return_inverse=True)
    g = int(inv.max()) + 1 if n else 0
    if g < 2:
        return None
    resid = np.bincount(inv, weights=correct.astype(np.float64) - float(np.mean(correct)), minlength=g)
    return float(math.sqrt(g / (g - 1) * float(np.sum(resid ** 2))) / n)


def evaluate_graph(engine, head, ds: Dataset, splits=tuple(SETTINGS), tau: float | None = None,
                   batch: int = 32) -> dict[str, SplitResult]:
    tau = engine.info.tau_default if tau is None else tau
    names = list(head.names)
    results = {}
    for split in splits:
        recs = [r for r in ds.split(split) if r.affordance in names]
        if not recs:
            continue
        outs = graph_outputs(engine, head, ds, {r.image for r in recs}, tau, batch)
        ks = [names.index(r.affordance) for r in recs]
        p_a = np.array([outs[r.image]["prob"][k] for r, k in zip(recs, ks, strict=True)])
        yhat_a = np.array([outs[r.image]["label"][k] for r, k in zip(recs, ks, strict=True)])
        u_a = np.array([outs[r.image]["uncertain"][k] for r, k in zip(recs, ks, strict=True)])
        y_a = np.array([r.label for r in recs])
        affs = np.array([r.affordance for r in recs])
        objects = [r.object_id or r.image for r in recs]
        correct = yhat_a == y_a.astype(bool)
        per = {a: float(correct[affs == a].mean()) for a in sorted(set(affs))}
        results[split] = SplitResult(split, len(recs), float(correct.mean()), expected_calibration_error(p_a, y_a),
                                     float(u_a.mean()), float(correct[~u_a].mean()) if (~u_a).any() else None, per,
                                     clustered_se(correct, objects), len(set(objects)))
    return results


def compare_settings(ours: dict[str, dict], reference: dict[str, dict], z: float = 1.96) -> list[dict]:
    """Per split: both accuracies, the difference, and whether it lies within ``z`` combined standard errors.

    ``ours`` and ``reference`` map split → {accuracy, se, n}: ``a4d-edge eval --json`` output,
    or a report's ``results.json`` (its shipped-model row of the settings section)."""
    rows = []
    for split in SETTINGS:
        a, b = ours.get(split), reference.get(split)
        if not a or not b or a.get("accuracy") is None or b.get("accuracy") is None:
            continue
        se = math.sqrt((a.get("se") or 0.0) ** 2 + (b.get("se") or 0.0) ** 2)
        diff = float(a["accuracy"]) - float(b["accuracy"])
        rows.append({"split": split, "accuracy": a["accuracy"], "reference": b["accuracy"], "difference": diff,
                     "combined_se": se, "within": bool(se > 0 and abs(diff) <= z * se), "n": a.get("n"),
                     "reference_n": b.get("n")})
    return rows


def format_comparison(rows: list[dict], z: float = 1.96) -> str:
    band = "±" + format(z, "g") + " SE"
    lines = [f"{'setting':<42} {'this run':>9} {'reference':>10} {'diff':>7} {band:>8}  verdict"]
    for r in rows:
        lines.append(f"{SETTINGS.get(r['split'], r['split']):<42} {r['accuracy']:>9.3f} {r['reference']:>10.3f} "
                     f"{r['difference']:>+7.3f} {z * r['combined_se']:>8.3f}  "
                     f"{'within sampling error' if r['within'] else 'OUTSIDE sampling error'}")
    return "\n".join(lines)


def format_results(results: dict[str, SplitResult], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'setting':<42} {'n':>6} {'accuracy':>9} {'± SE':>6} {'ECE':>7} {'uncertain':>10} "
                 f"{'acc|certain':>12}")
    for split, r in results.items():
        ac = "—" if r.accuracy_when_certain is None else f"{r.accuracy_when_certain:.3f}"
        se = "—" if r.se is None else f"{r.se:.3f}"
        lines.append(f"{SETTINGS.get(split, split):<42} {r.n:>6} {r.accuracy:>9.3f} {se:>6} {r.ece:>7.3f} "
                     f"{r.uncertain_rate:>10.3f} {ac:>12}")
    return "\n".join(lines)


def results_json(results: dict[str, SplitResult]) -> str:
    return json.dumps({k: vars(v) for k, v in results.items()}, indent=2)
