"""Split-conformal uncertainty per affordance, expressed in the fused graph's own contract.

Why: isotonic η with a τ band says "uncertain" where the calibrated probability is
middling, which promises nothing about how often the answer is wrong. Split conformal
prediction promises coverage: the set of labels that conform to the calibration data
holds the true label with probability ≥ 1 − α. A4D (CoRL 2026 preprint) names this as
future work. Here a prediction is *uncertain* when its conformal set holds both labels.

The score is the graph's own λ, unclipped (as the isotonic tables, ``method.calibrate``):
clipping to [0, 1] tied most calibration scores at 0 or 1 and made the sets conservative.
The sets are label-conditional (Mondrian) per axis, fitted on the ``calib`` split: label 1
is in the set when ``λ ≥ lo`` and label 0 when ``λ ≤ hi``, where ``lo`` and ``hi`` are order
statistics of the calibration scores of each class. So each class is covered with probability
≥ 1 − α (labels are imbalanced: a marginal guarantee could leave the rare class
uncovered), and the thresholds are float32 calibration scores, compared exactly.

The runtime and the graph need no change: :func:`fold_into_tables` bends the isotonic
tables so that ``τ < η < 1 − τ`` (the graph's uncertain rule, at the bundle's
``tau_default``) holds exactly when ``lo ≤ λ ≤ hi``. η stays the isotonic value wherever
that already agrees, and is pushed just past τ or 1 − τ where it does not. The reference
is :func:`uncertain`; ``tests/core/test_conformal.py`` proves the folded tables, the
graph and the runtime engine give the same decisions on every float32 boundary case.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .method import CalibrationTables, check_tau

F32 = np.float32
MARGIN = F32(2e-6)  # distance of folded values from τ and 1 − τ: above float32 interpolation rounding (~3e-7)


@dataclass(frozen=True)
class ConformalThresholds:
    """Per-axis conformal sets: label 1 ∈ set ⇔ λ ≥ lo, label 0 ∈ set ⇔ λ ≤ hi (float32; ±inf = always)."""

    names: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    alpha: float
    n_pos: tuple[int, ...]
    n_neg: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", np.asarray(self.lo, F32))
        object.__setattr__(self, "hi", np.asarray(self.hi, F32))
        k = len(self.names)
        if self.lo.shape != (k,) or self.hi.shape != (k,) or len(self.n_pos) != k or len(self.n_neg) != k:
            raise ValueError(f"conformal thresholds for {k} axes need lo, hi, n_pos and n_neg of length {k}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")

    def to_dict(self) -> dict:
        def f(v: float) -> float | str:
            return float(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")

        return {"alpha": self.alpha, "axes": {n: {"lo": f(float(lo)), "hi": f(float(hi)), "n_pos": p, "n_neg": q}
                                             for n, lo, hi, p, q in zip(self.names, self.lo, self.hi, self.n_pos,
                                                                        self.n_neg, strict=True)}}


def order_statistic_index(n: int, alpha: float) -> int:
    """1-based rank ⌈(1 − α)(n + 1)⌉ of the split-conformal quantile; > n means the set always holds the label."""
    return int(math.ceil((1.0 - alpha) * (n + 1) - 1e-9))


def class_threshold(r: np.ndarray, label: int, alpha: float) -> F32:
    """The threshold of one class from its calibration scores (float32 λ of that class only).

    Label 1 conforms when λ is not among the lowest: nonconformity −λ, so 1 ∈ set ⇔
    λ ≥ the (n + 1 − q)-th smallest score, q = ⌈(1 − α)(n + 1)⌉. Label 0 mirrors it:
    0 ∈ set ⇔ λ ≤ the q-th smallest score. Too few scores (q > n): always in the set.
    """
    r = np.sort(np.asarray(r, F32).ravel())
    n = int(r.size)
    q = order_statistic_index(n, alpha)
    if q > n:
        return F32(-np.inf) if label == 1 else F32(np.inf)
    return F32(r[n - q]) if label == 1 else F32(r[q - 1])


def fit_thresholds(r: np.ndarray, y: np.ndarray, mask: np.ndarray, names: Sequence[str],
                   alpha: float) -> ConformalThresholds:
    """Mondrian split-conformal thresholds per axis from calibration scores λ [N, K] (float32, unclipped, as
    the graph computes them), labels y [N, K] and which (image, axis) pairs are labelled."""
    r = np.asarray(r, F32)
    y = np.asarray(y)
    mask = np.asarray(mask, bool)
    lo, hi, n_pos, n_neg = [], [], [], []
    for k in range(len(names)):
        m = mask[:, k]
        pos, neg = r[m & (y[:, k] == 1), k], r[m & (y[:, k] == 0), k]
        lo.append(class_threshold(pos, 1, alpha))
        hi.append(class_threshold(neg, 0, alpha))
        n_pos.append(int(pos.size))
        n_neg.append(int(neg.size))
    return ConformalThresholds(tuple(names), np.array(lo, F32), np.array(hi, F32), float(alpha),
                               tuple(n_pos), tuple(n_neg))


def prediction_sets(r: np.ndarray, th: ConformalThresholds) -> tuple[np.ndarray, np.ndarray]:
    """(label 1 in the set, label 0 in the set), each bool [N, K]."""
    r = np.asarray(r, F32)
    return r >= th.lo[None, :], r <= th.hi[None, :]


def uncertain(r: np.ndarray, th: ConformalThresholds) -> np.ndarray:
    """The reference: uncertain ⇔ the conformal set holds both labels."""
    has1, has0 = prediction_sets(r, th)
    both: np.ndarray = has1 & has0
    return both


def covered(r: np.ndarray, y: np.ndarray, th: ConformalThresholds) -> np.ndarray:
    """Whether each prediction's set holds its true label."""
    has1, has0 = prediction_sets(r, th)
    out: np.ndarray = np.where(np.asarray(y) == 1, has1, has0)
    return out


# ---------------------------------------------------------------- folding into the graph's tables

def _knots(tables: CalibrationTables, k: int) -> tuple[np.ndarray, np.ndarray]:
    x, y = tables.x[k].astype(np.float64), tables.y[k].astype(np.float64)
    m = len(x)
    while m > 2 and x[m - 1] == x[m - 2] and y[m - 1] == y[m - 2]:
        m -= 1
    return x[:m], y[:m]


def _iso(x: np.ndarray, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The table as a function (sklearn's clip-and-interpolate), in float64, for building knots.

    Ties in x (a jump) take the left value at the knot, as the graph does."""
    rc = np.clip(r, x[0], x[-1])
    seg = np.sum(x[None, 1:] < rc[:, None], axis=1)
    x_lo, x_hi, y_lo, y_hi = x[seg], x[seg + 1], y[seg], y[seg + 1]
    dx = x_hi - x_lo
    return np.where(dx > 0, y_lo + (y_hi - y_lo) * (rc - x_lo) / np.where(dx > 0, dx, 1.0), y_lo)


def _crossings(x: np.ndarray, y: np.ndarray, level: float, a: float, b: float) -> list[float]:
    """Where the piecewise-linear table crosses ``level`` strictly inside (a, b)."""
    out = []
    for j in range(len(x) - 1):
        if x[j + 1] > x[j] and (y[j] - level) * (y[j + 1] - level) < 0:
            xc = x[j] + (level - y[j]) * (x[j + 1] - x[j]) / (y[j + 1] - y[j])
            if a < xc < b:
                out.append(float(xc))
    return out


def _piece(x: np.ndarray, y: np.ndarray, a: float, b: float, levels: Sequence[float]) -> np.ndarray:
    """Positions in [a, b] where the folded function may bend: the ends, the table's knots, the crossings."""
    pts = [a, b] + [float(v) for v in x if a < v < b]
    for lv in levels:
        pts += _crossings(x, y, lv, a, b)
    return np.unique(np.clip(np.asarray(pts, np.float64).astype(F32), F32(a), F32(b))).astype(np.float64)


def _domain(x: np.ndarray, lo: float, hi: float) -> tuple[F32, F32]:
    """The λ range the folded knots span: the table's knots and the finite thresholds, one float32
    step beyond on each side, so a λ clamped to it still lies on the right side of ``lo`` and ``hi``."""
    pts = [float(x[0]), float(x[-1])] + [v for v in (lo, hi) if math.isfinite(v)]
    a = np.nextafter(F32(min(pts)), F32(-np.inf))
    b = np.nextafter(F32(max(pts)), F32(np.inf))
    return F32(a), F32(b)


def fold_axis(x: np.ndarray, y: np.ndarray, lo: float, hi: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Knots of one axis whose graph evaluation gives ``τ < η < 1 − τ`` ⇔ ``lo ≤ λ ≤ hi`` for every λ.

    Below the band η = min(iso, τ − m), in it clip(iso, τ + m, 1 − τ − m), above it
    max(iso, 1 − τ) (m = :data:`MARGIN`). The knots span :func:`_domain`, beyond which the
    graph's clamp to the knot range keeps the side of the band. The graph's table lookup
    is left-continuous at a repeated knot (λ equal to the knot takes the left value), so
    the jump into the band sits at the float32 just below ``lo`` and the jump out of it
    at ``hi`` itself.
    """
    t = F32(tau)
    u = F32(1.0) - t  # what the graph computes as 1 − τ
    cap_lo, band_lo, band_hi = float(t - MARGIN), float(t + MARGIN), float(u - MARGIN)
    a32, b32 = _domain(x, lo, hi)
    a, b = float(a32), float(b32)
    lo32 = F32(lo) if math.isfinite(lo) else a32  # lo = −inf: label 1 is always in the set
    hi32 = F32(hi) if math.isfinite(hi) else b32  # hi = +inf: label 0 is always in the set
    xs: list[float] = []
    ys: list[float] = []

    def add(px: np.ndarray, py: np.ndarray) -> None:
        xs.extend(float(v) for v in px)
        ys.extend(float(v) for v in py)

    if lo32 > hi32:  # empty band: nothing is uncertain; switch where the sets flip
        # λ ≤ s gets the left (low) value: s ∈ [hi, lo) so that λ = lo is already high
        s = float(min(max(F32(0.5), hi32), np.nextafter(lo32, F32(-np.inf))))
        px = _piece(x, y, a, s, [cap_lo])
        add(px, np.minimum(_iso(x, y, px), cap_lo))
        px = _piece(x, y, s, b, [float(u)])
        add(px, np.maximum(_iso(x, y, px), float(u)))
    else:
        start = float(lo32)
        if lo32 > a32:
            below_end = float(np.nextafter(lo32, F32(-np.inf)))
            px = _piece(x, y, a, below_end, [cap_lo]) if below_end > a else np.array([a, below_end])
            add(px, np.minimum(_iso(x, y, px), cap_lo))
            start = below_end  # the band's first knot repeats it: λ = lo already lies past the jump
        px = _piece(x, y, start, float(hi32), [band_lo, band_hi])
        py = np.clip(_iso(x, y, np.maximum(px, float(lo32))), band_lo, band_hi)
        add(px, py)
        if hi32 < b32:
            px = _piece(x, y, float(hi32), b, [float(u)])
            add(px, np.maximum(_iso(x, y, px), float(u)))
    kx = np.asarray(xs, F32)
    ky = np.clip(np.maximum.accumulate(np.asarray(ys, np.float64)), 0.0, 1.0).astype(F32)
    return kx, ky


def fold_into_tables(tables: CalibrationTables, th: ConformalThresholds, tau: float,
                     keep: Sequence[bool] | None = None) -> CalibrationTables:
    """Tables that make the graph's ``uncertain`` output the conformal rule at this ``tau``.

    ``keep[k]``: leave axis k's table as it is (no calibration data, so no conformal set).
    """
    check_tau(tau)
    if tables.k != len(th.names):
        raise ValueError(f"{tables.k} tables for {len(th.names)} conformal axes")
    knots = []
    for k in range(tables.k):
        x, y = _knots(tables, k)
        if keep is not None and keep[k]:
            knots.append((x.astype(F32), y.astype(F32)))
        else:
            knots.append(fold_axis(x, y, float(th.lo[k]), float(th.hi[k]), tau))
    return CalibrationTables.from_knots(knots)
