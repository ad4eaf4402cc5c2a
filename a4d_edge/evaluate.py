"""Accuracy and calibration per paper setting (A–D), measured through the fused graph.

This is the deployed path: onnxruntime on the graph the robot runs, fed the head of a
bundle, on the dataset's crops prepared exactly as the runtime prepares them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from .dataset import Dataset
from .method import expected_calibration_error
from .preprocess import load_image, prepare

SETTINGS = {"test_A": "A: seen classes × seen affordances", "test_B": "B: unseen classes × seen affordances",
            "test_C": "C: seen classes × unseen affordances", "test_D": "D: unseen classes × unseen affordances"}


@dataclass
class SplitResult:
    split: str
    n: int
    accuracy: float
    ece: float
    uncertain_rate: float
    accuracy_when_certain: float | None
    per_affordance: dict = field(default_factory=dict)


def evaluate_graph(engine, head, ds: Dataset, splits=tuple(SETTINGS), tau: float | None = None,
                   batch: int = 32) -> dict[str, SplitResult]:
    tau = engine.info.tau_default if tau is None else tau
    names = list(head.names)
    results = {}
    for split in splits:
        recs = [r for r in ds.split(split) if r.affordance in names]
        if not recs:
            continue
        images = sorted({r.image for r in recs})
        idx = {im: i for i, im in enumerate(images)}
        outs = []
        for i in range(0, len(images), batch):
            crops = np.stack([prepare(load_image(ds.root / im), engine.info.preprocess) for im in images[i:i + batch]])
            outs.append(engine.run(crops, head, tau))
        prob = np.concatenate([o["prob"] for o in outs])
        label = np.concatenate([o["label"] for o in outs])
        unc = np.concatenate([o["uncertain"] for o in outs])
        p, yhat, u, y, affs = [], [], [], [], []
        for r in recs:
            k = names.index(r.affordance)
            j = idx[r.image]
            p.append(prob[j, k])
            yhat.append(label[j, k])
            u.append(unc[j, k])
            y.append(r.label)
            affs.append(r.affordance)
        p_a, yhat_a, u_a, y_a = (np.asarray(v) for v in (p, yhat, u, y))
        correct = yhat_a == y_a.astype(bool)
        per = {a: float(correct[np.asarray(affs) == a].mean()) for a in sorted(set(affs))}
        results[split] = SplitResult(split, len(recs), float(correct.mean()), expected_calibration_error(p_a, y_a),
                                     float(u_a.mean()), float(correct[~u_a].mean()) if (~u_a).any() else None, per)
    return results


def format_results(results: dict[str, SplitResult], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'setting':<42} {'n':>6} {'accuracy':>9} {'ECE':>7} {'uncertain':>10} {'acc|certain':>12}")
    for split, r in results.items():
        ac = "—" if r.accuracy_when_certain is None else f"{r.accuracy_when_certain:.3f}"
        lines.append(f"{SETTINGS.get(split, split):<42} {r.n:>6} {r.accuracy:>9.3f} {r.ece:>7.3f} "
                     f"{r.uncertain_rate:>10.3f} {ac:>12}")
    return "\n".join(lines)


def results_json(results: dict[str, SplitResult]) -> str:
    return json.dumps({k: vars(v) for k, v in results.items()}, indent=2)
