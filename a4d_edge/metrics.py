"""The decision metrics every learner, the gate, the few-shot curves and the eval report use.

One definition of each figure: :func:`balanced_accuracy` (the mean of the per-class
recalls, 0.5 for any constant answer) and :func:`constant_guess` (the better of
always-0 / always-1, chosen on the labels themselves: an upper bound for anything that
ignores the image). Per crop (:func:`decision_metrics`) or by object
(:func:`balanced_by_object`: crops of one object are not independent, so there each
object counts once). ECE is ``a4d_edge.method.expected_calibration_error``; λ and the
decision λ > ½ come from ``a4d_edge.method``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from a4d_edge.method import AxisSet, decide, project

if TYPE_CHECKING:
    from .data import LabelledSet


def balanced_accuracy(recalls: Iterable[float | None]) -> float | None:
    """The mean of the per-class recalls (TPR, TNR) over the classes present; None when none is."""
    present = [r for r in recalls if r is not None]
    return float(np.mean(present)) if present else None


def decision_metrics(pred: np.ndarray, labels: np.ndarray) -> dict:
    """Accuracy and balanced accuracy (mean of the per-class recalls over the classes present)."""
    pred = np.asarray(pred).astype(bool).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    n = int(y.size)
    if n == 0:
        return {"n": 0, "n_pos": 0, "accuracy": None, "balanced_accuracy": None, "tpr": None, "tnr": None}
    tpr = float((pred[y]).mean()) if y.any() else None
    tnr = float((~pred[~y]).mean()) if (~y).any() else None
    return {"n": n, "n_pos": int(y.sum()), "accuracy": float((pred == y).mean()),
            "balanced_accuracy": balanced_accuracy((tpr, tnr)), "tpr": tpr, "tnr": tnr}


def constant_guess(labels: np.ndarray | Sequence[int], groups: np.ndarray | Sequence[str] | None = None) -> dict:
    """The best constant guess: the better of always-0 / always-1 by accuracy, chosen on ``labels`` themselves.

    Without ``groups``: that guess's :func:`decision_metrics` and its ``value``. With
    ``groups`` (one per label, e.g. the affordance of each record): the best guess of each
    group, ``accuracy`` over every label together, ``per_group`` accuracy and ``values``.
    """
    y = np.asarray(labels).astype(int).ravel()
    if groups is None:
        value = int(y.mean() >= 0.5) if y.size else 0
        m = decision_metrics(np.full(y.shape, bool(value)), y)
        m["value"] = value
        return m
    g = np.asarray(groups, dtype=object).ravel()
    per: dict[Any, dict] = {}
    correct = 0
    for k in sorted(set(g.tolist())):
        yk = y[g == k]
        m = constant_guess(yk)
        correct += max(int(yk.sum()), int(yk.size - yk.sum()))  # right answers of the better guess
        per[k] = m
    return {"n": int(y.size), "accuracy": correct / y.size if y.size else None,
            "per_group": {k: m["accuracy"] for k, m in per.items()}, "values": {k: m["value"] for k, m in per.items()}}


def axis_metrics(axes: AxisSet, name: str, data: LabelledSet) -> dict:
    """Decision metrics of one axis (λ > ½, from ``a4d_edge.method``) on labelled crops."""
    k = axes.names.index(name)
    lam = project(data.embeddings, axes)[:, k]
    return decision_metrics(decide(lam), data.labels)


def object_recalls(correct: np.ndarray, labels: np.ndarray, object_ids: Sequence[str]) -> dict:
    """Per class: the mean over objects of each object's fraction of right crops, and the object count.

    Crops of one object are not independent, so the unit of evidence is the object: an
    object photographed ten times counts once.
    """
    correct = np.asarray(correct, dtype=np.float64).ravel()
    labels = np.asarray(labels).astype(int).ravel()
    out: dict[str, Any] = {}
    for c, name in ((1, "pos"), (0, "neg")):
        per: dict[str, list[float]] = {}
        for ok, y, o in zip(correct, labels, object_ids, strict=True):
            if y == c:
                per.setdefault(str(o), []).append(float(ok))
        means = [float(np.mean(v)) for v in per.values()]
        out[f"{name}_objects"] = len(means)
        out[f"{name}_recall"] = float(np.mean(means)) if means else None
    return out


def balanced_by_object(correct: np.ndarray, labels: np.ndarray, object_ids: Sequence[str]) -> dict:
    """Balanced accuracy by object (the mean of the two per-class recalls), with the recalls and counts.

    None unless both classes are present: a figure by object is only read with both.
    """
    r = object_recalls(correct, labels, object_ids)
    both = r["pos_recall"] is not None and r["neg_recall"] is not None
    ba = balanced_accuracy((r["pos_recall"], r["neg_recall"])) if both else None
    return {"balanced_accuracy": ba, **r}
