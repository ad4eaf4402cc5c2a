"""Per-record predictions and the numbers every section reads off them.

A :class:`Predictions` table has one row per labelled (image, affordance) record: its
split, object, λ and (when calibrated) η. Sections select rows and call the metric
functions here, so "accuracy", "balanced accuracy" and "best constant guess" mean the same
thing in every table of the report; those two figures are defined once, in
``a4d_edge.metrics``, for the report, the discovery peer and the few-shot curves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..dataset import Record
from ..evaluate import clustered_se
from ..method import (
    AxisSet,
    CalibrationTables,
    calibrate,
    decide,
    expected_calibration_error,
    l2_normalize,
    project,
    score,
)
from ..metrics import constant_guess, decision_metrics

F32 = np.float32


@dataclass
class Predictions:
    """Row-aligned arrays; ``eta`` is None until a calibration has been applied."""

    split: np.ndarray
    affordance: np.ndarray
    object_id: np.ndarray
    object_class: np.ndarray
    image: np.ndarray
    y: np.ndarray
    lam: np.ndarray
    eta: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.y.size)

    @property
    def r(self) -> np.ndarray:
        return score(self.lam)

    @property
    def label(self) -> np.ndarray:
        return decide(self.lam)

    @property
    def correct(self) -> np.ndarray:
        out: np.ndarray = self.label == self.y.astype(bool)
        return out

    def select(self, mask: np.ndarray) -> Predictions:
        m = np.asarray(mask, bool)
        return Predictions(self.split[m], self.affordance[m], self.object_id[m], self.object_class[m],
                           self.image[m], self.y[m], self.lam[m], None if self.eta is None else self.eta[m])

    def where(self, splits: Sequence[str] | None = None, affordances: Sequence[str] | None = None) -> Predictions:
        m = np.ones(len(self), bool)
        if splits is not None:
            m &= np.isin(self.split, list(splits))
        if affordances is not None:
            m &= np.isin(self.affordance, list(affordances))
        return self.select(m)

    def with_tables(self, names: Sequence[str], tables: CalibrationTables) -> Predictions:
        """η = iso(λ) from per-axis tables (``method.calibrate``, float32, as the graph applies them)."""
        k = np.array([list(names).index(a) for a in self.affordance], np.int64)
        lam = np.zeros((len(self), len(names)), F32)
        lam[np.arange(len(self)), k] = self.lam
        eta = calibrate(lam, tables)[np.arange(len(self)), k] if len(self) else np.zeros(0, F32)
        return Predictions(self.split, self.affordance, self.object_id, self.object_class, self.image, self.y,
                           self.lam, eta.astype(F32))


def _records_arrays(records: Sequence[Record]) -> dict[str, np.ndarray]:
    return {"split": np.array([r.split for r in records], dtype=object),
            "affordance": np.array([r.affordance for r in records], dtype=object),
            "object_id": np.array([r.object_id or r.image for r in records], dtype=object),
            "object_class": np.array([r.object_class for r in records], dtype=object),
            "image": np.array([r.image for r in records], dtype=object),
            "y": np.array([r.label for r in records], np.int64)}


def from_embeddings(records: Sequence[Record], z_by_image: dict[str, np.ndarray], axes: AxisSet) -> Predictions:
    """λ of each record from image embeddings (the numpy reference of the graph's head)."""
    recs = [r for r in records if r.affordance in axes.names]
    images = sorted({r.image for r in recs})
    if not recs:
        return Predictions(**_records_arrays([]), lam=np.zeros(0, F32))
    idx = {im: i for i, im in enumerate(images)}
    lam_all = project(l2_normalize(np.stack([z_by_image[im] for im in images])), axes)
    k = [axes.names.index(r.affordance) for r in recs]
    lam = lam_all[[idx[r.image] for r in recs], k].astype(F32)
    return Predictions(**_records_arrays(recs), lam=lam)


def from_graph_outputs(records: Sequence[Record], names: Sequence[str], lam_by_image: dict[str, np.ndarray],
                       prob_by_image: dict[str, np.ndarray]) -> Predictions:
    recs = [r for r in records if r.affordance in names]
    k = {n: i for i, n in enumerate(names)}
    lam = np.array([lam_by_image[r.image][k[r.affordance]] for r in recs], F32)
    eta = np.array([prob_by_image[r.image][k[r.affordance]] for r in recs], F32)
    return Predictions(**_records_arrays(recs), lam=lam, eta=eta)


# ---------------------------------------------------------------- decision metrics

def mean_over_affordances(p: Predictions) -> float | None:
    """Balanced accuracy (``a4d_edge.metrics``) of each affordance's rows, averaged over affordances."""
    vals = [decision_metrics(p.label[m], p.y[m])["balanced_accuracy"]
            for m in (p.affordance == a for a in sorted(set(p.affordance)))]
    present = [v for v in vals if v is not None]
    return float(np.mean(present)) if present else None


def constant_accuracy(p: Predictions) -> float | None:
    """Accuracy of the best constant guess per affordance (``a4d_edge.metrics.constant_guess``)."""
    acc: float | None = constant_guess(p.y, p.affordance)["accuracy"]
    return acc


def decision_summary(p: Predictions, tau: float | None = None) -> dict:
    """n, accuracy (± object-clustered SE), balanced accuracy, constant guess, and with η: ECE and uncertain rate."""
    if not len(p):
        return {"n": 0}
    c = p.correct
    out: dict = {"n": len(p), "objects": int(len(set(p.object_id))), "accuracy": float(np.mean(c)),
                 "se": clustered_se(c, p.object_id), "balanced_accuracy": mean_over_affordances(p),
                 "constant_accuracy": constant_accuracy(p),
                 "per_affordance": {a: float(np.mean(c[p.affordance == a])) for a in sorted(set(p.affordance))}}
    if p.eta is not None:
        out["ece"] = expected_calibration_error(p.eta, p.y)
        out["ece_raw"] = expected_calibration_error(p.r, p.y)
        if tau is not None:
            unc = (p.eta > F32(tau)) & (p.eta < F32(1.0) - F32(tau))
            out["uncertain_rate"] = float(np.mean(unc))
            out["accuracy_when_certain"] = float(np.mean(c[~unc])) if (~unc).any() else None
    return out


# ---------------------------------------------------------------- calibration, ranking, deferral

def reliability(prob: np.ndarray, y: np.ndarray, bins: int = 10) -> dict:
    """Equal-width bins (the ECE's): mean prediction, observed frequency and count per non-empty bin."""
    prob = np.asarray(prob, np.float64)
    edges = np.linspace(0, 1, bins + 1)
    idx = np.clip(np.digitize(prob, edges[1:-1], right=True), 0, bins - 1)
    rows = []
    for b in range(bins):
        m = idx == b
        if m.any():
            rows.append({"bin": b, "mean_pred": float(prob[m].mean()), "freq": float(np.mean(y[m])), "n": int(m.sum())})
    return {"bins": bins, "rows": rows, "ece": expected_calibration_error(prob, y, bins) if prob.size else None}


def confidence(p: Predictions, by: str) -> np.ndarray:
    """How sure a prediction is: ``eta`` → |η − ½|, ``lambda`` → |λ − ½| (ties broken by the other)."""
    lam_c = np.abs(p.lam.astype(np.float64) - 0.5)
    if by == "lambda":
        return lam_c
    if p.eta is None:
        raise ValueError("ranking by η needs calibrated predictions")
    return np.abs(p.eta.astype(np.float64) - 0.5) + 1e-9 * lam_c / (1.0 + lam_c)


def risk_coverage(p: Predictions, by: str, points: int = 51) -> dict:
    """Error rate of the most confident fraction kept (coverage), and the area under it (AURC)."""
    n = len(p)
    if n == 0:
        return {"coverage": [], "risk": [], "aurc": None}
    order = np.argsort(-confidence(p, by), kind="stable")
    err = (~p.correct[order]).astype(np.float64)
    cum = np.cumsum(err) / np.arange(1, n + 1)
    aurc = float(np.mean(cum))
    cov = np.linspace(1.0 / n, 1.0, min(points, n))
    risk = [float(cum[max(0, int(round(c * n)) - 1)]) for c in cov]
    return {"coverage": [float(c) for c in cov], "risk": risk, "aurc": aurc}


def fallback_curve(p: Predictions, by: str, fractions: Sequence[float]) -> list[dict]:
    """Send the least confident fraction to an oracle that answers correctly; accuracy of the whole."""
    n = len(p)
    if n == 0:
        return []
    order = np.argsort(confidence(p, by), kind="stable")  # least confident first
    correct = p.correct.astype(np.float64)
    out = []
    for f in fractions:
        k = int(round(f * n))
        kept = order[k:]
        out.append({"deferred": k / n, "accuracy": float((correct[kept].sum() + k) / n),
                    "accuracy_kept": float(correct[kept].mean()) if kept.size else None})
    return out


def tau_sweep(p: Predictions, taus: Sequence[float]) -> list[dict]:
    """The runtime's rule τ < η < 1 − τ as the trigger: fraction sent and accuracy with the oracle."""
    if p.eta is None or not len(p):
        return []
    correct = p.correct
    out = []
    for t in taus:
        unc = (p.eta > F32(t)) & (p.eta < F32(1.0) - F32(t))
        out.append({"tau": float(t), "deferred": float(np.mean(unc)),
                    "accuracy": float((correct[~unc].sum() + unc.sum()) / len(p)),
                    "accuracy_kept": float(np.mean(correct[~unc])) if (~unc).any() else None})
    return out


def deferred_for_accuracy(curve: list[dict], target: float) -> float | None:
    """The smallest deferred fraction on a fallback curve that reaches ``target`` accuracy."""
    ok = [c["deferred"] for c in curve if c["accuracy"] >= target]
    return min(ok) if ok else None


def accuracy_at(curve: list[dict], deferred: float) -> float | None:
    """Accuracy on a fallback curve at the point closest to ``deferred``."""
    if not curve:
        return None
    best = min(curve, key=lambda c: abs(c["deferred"] - deferred))
    return float(best["accuracy"])


# ---------------------------------------------------------------- intervals

def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float] | None:
    if n == 0:
        return None
    from scipy.stats import beta

    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def binomial_interval(p: float, n: int, level: float = 0.95) -> tuple[float, float] | None:
    """Central interval of Binomial(n, p)/n: where an empirical rate of n draws falls."""
    if n == 0:
        return None
    from scipy.stats import binom

    a = (1 - level) / 2
    return float(binom.ppf(a, n, p)) / n, float(binom.ppf(1 - a, n, p)) / n
