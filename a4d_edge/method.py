"""The A4D method in numpy: the one reference definition of every formula.

The ONNX graph (``a4d_edge.export``) and the torch training code are tested against
these functions, never against copies of themselves. Everything is float32, as the
deployed graph computes it.

- axis ``u_a = z_a − z_ā`` from unit-norm text embeddings of the affordance and antonym;
- projection ``λ_a(z) = ⟨z − z_ā, u_a⟩ / ‖u_a‖²`` (0 at the antonym, 1 at the affordance);
- decision ``λ_a > ½`` (⇔ ``cos(z, z_a) > cos(z, z_ā)`` for unit-norm text embeddings);
- calibrated ``η_a = iso_a(λ_a)`` (:func:`calibrate`): the isotonic table applied to the
  unclipped λ, fitted on λ (graph contract ``a4d.fused/v2``); the score ``r_a = clip(λ_a, 0, 1)``
  (:func:`score`) is kept for the paper's metrics and reports only;
- uncertain ⇔ ``τ < η_a < 1 − τ``;
- state: ``present`` (η_a ≥ 1 − τ), ``absent`` (η_a ≤ τ), else ``uncertain`` — the one
  decision a planner should act on. The paper's label ``λ_a > ½`` is geometric and can
  disagree with a calibrated η (η = 0.86 with λ < ½ happens), so it is kept for the paper's
  rule only.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from . import contract

F32 = np.float32


def l2_normalize(x: npt.ArrayLike, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    x = np.asarray(x, dtype=F32)
    norm = np.sqrt(np.sum(x * x, axis=axis, keepdims=True))
    out: np.ndarray = (x / np.maximum(norm, F32(eps))).astype(F32)
    return out


@dataclass(frozen=True)
class AxisSet:
    """K affordance axes in a D-dimensional embedding space."""

    names: tuple[str, ...]
    axis_pos: np.ndarray  # [K, D] unit-norm text embedding of each affordance prompt
    axis_neg: np.ndarray  # [K, D] unit-norm text embedding of each antonym prompt

    def __post_init__(self) -> None:
        pos = np.ascontiguousarray(self.axis_pos, dtype=F32)
        neg = np.ascontiguousarray(self.axis_neg, dtype=F32)
        object.__setattr__(self, "axis_pos", pos)
        object.__setattr__(self, "axis_neg", neg)
        object.__setattr__(self, "names", tuple(self.names))
        if pos.ndim != 2 or pos.shape != neg.shape:
            raise ValueError(f"axis_pos {pos.shape} and axis_neg {neg.shape} must both be [K, D]")
        if len(self.names) != pos.shape[0]:
            raise ValueError(f"{len(self.names)} names for {pos.shape[0]} axes")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"duplicate affordance names: {self.names}")
        if not (np.isfinite(pos).all() and np.isfinite(neg).all()):
            raise ValueError("axis embeddings contain NaN or infinity")
        if np.any(self.sq_norm <= 0):
            bad = [n for n, s in zip(self.names, self.sq_norm, strict=True) if s <= 0]
            raise ValueError(f"axes with identical affordance and antonym embeddings: {bad}")

    @classmethod
    def from_text_embeddings(cls, names: Iterable[str], z_pos: npt.ArrayLike, z_neg: npt.ArrayLike) -> AxisSet:
        return cls(tuple(names), l2_normalize(z_pos), l2_normalize(z_neg))

    @property
    def k(self) -> int:
        return int(self.axis_pos.shape[0])

    @property
    def dim(self) -> int:
        return int(self.axis_pos.shape[1])

    @property
    def direction(self) -> np.ndarray:
        """``u = z_a − z_ā``, [K, D]."""
        u: np.ndarray = (self.axis_pos - self.axis_neg).astype(F32)
        return u

    @property
    def sq_norm(self) -> np.ndarray:
        u = self.direction
        return np.asarray(np.sum(u * u, axis=1, dtype=F32))

    def select(self, names: Sequence[str]) -> AxisSet:
        idx = [self.names.index(n) for n in names]
        return AxisSet(tuple(names), self.axis_pos[idx], self.axis_neg[idx])


def similarities(z: np.ndarray, axes: AxisSet) -> tuple[np.ndarray, np.ndarray]:
    """``cos(z, z_a)`` and ``cos(z, z_ā)`` for unit-norm z, each [N, K]."""
    z = np.asarray(z, dtype=F32)
    return (z @ axes.axis_pos.T).astype(F32), (z @ axes.axis_neg.T).astype(F32)


def project(z: np.ndarray, axes: AxisSet) -> np.ndarray:
    """λ = ⟨z − z_ā, u⟩ / ‖u‖², [N, K]."""
    z = np.asarray(z, dtype=F32)
    u = axes.direction
    offset = np.sum(axes.axis_neg * u, axis=1, dtype=F32)
    lam: np.ndarray = ((z @ u.T - offset) / axes.sq_norm).astype(F32)
    return lam


def decide(lam: np.ndarray) -> np.ndarray:
    label: np.ndarray = np.asarray(lam) > F32(0.5)
    return label


def score(lam: np.ndarray) -> np.ndarray:
    """r = clip(λ, 0, 1): the paper's score, for its metrics and reports (η is calibrated on λ itself)."""
    return np.clip(np.asarray(lam, dtype=F32), F32(0.0), F32(1.0))


def uncertain(prob: np.ndarray, tau: float) -> np.ndarray:
    """τ < η < 1 − τ."""
    check_tau(tau)
    prob = np.asarray(prob, dtype=F32)
    t = F32(tau)
    band: np.ndarray = (prob > t) & (prob < F32(1.0) - t)
    return band


# The three states of one affordance, in the order of their codes (see :func:`state`).
STATES = ("absent", "uncertain", "present")
_STATE_NAMES = np.asarray(STATES, dtype=object)  # indexed by the codes, built once


def state(prob: npt.ArrayLike, tau: float) -> np.ndarray:
    """Per affordance ``present`` (η ≥ 1 − τ), ``absent`` (η ≤ τ) or ``uncertain``, as strings.

    The complement of :func:`uncertain` split by side, in the same float32 arithmetic as the
    graph's ``uncertain`` output, so ``state == "uncertain"`` ⇔ ``uncertain`` exactly.
    """
    check_tau(tau)
    p = np.asarray(prob, dtype=F32)
    t = F32(tau)
    code = np.where(p >= F32(1.0) - t, 2, np.where(p <= t, 0, 1))
    out: np.ndarray = _STATE_NAMES[code]
    return out


check_tau = contract.check_tau  # one definition of the τ range, shared with the wire schema


@dataclass(frozen=True)
class CalibrationTables:
    """Per-axis isotonic tables: knots ``x[k, :m_k]`` (strictly increasing) and ``y``.

    Stored padded to ``[K, M]`` by repeating each axis's last knot, which is exactly
    how the graph consumes them. Applying a table is sklearn's
    ``IsotonicRegression(out_of_bounds="clip").predict``: clip to the knot range, find
    the segment (``x_lo < r ≤ x_hi``), interpolate linearly.
    """

    x: np.ndarray  # [K, M] float32
    y: np.ndarray  # [K, M] float32

    def __post_init__(self) -> None:
        x = np.ascontiguousarray(self.x, dtype=F32)
        y = np.ascontiguousarray(self.y, dtype=F32)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        if x.ndim != 2 or x.shape != y.shape or x.shape[1] < 2:
            raise ValueError(f"calibration knots must be [K, M≥2]; got x {x.shape}, y {y.shape}")
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise ValueError("calibration tables contain NaN or infinity")
        if np.any(np.diff(x, axis=1) < 0):
            raise ValueError("calibration knots x must be non-decreasing along each axis")
        if np.any(np.diff(y, axis=1) < 0):
            raise ValueError("calibration values y must be non-decreasing (isotonic) along each axis")
        if y.min() < 0 or y.max() > 1:
            raise ValueError("calibration values y must lie in [0, 1]")

    @property
    def k(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def from_knots(cls, knots: list[tuple[np.ndarray, np.ndarray]], pad_to: int | None = None) -> CalibrationTables:
        """Pad per-axis knot lists (e.g. sklearn's ``X_thresholds_``, ``y_thresholds_``)."""
        if not knots:
            raise ValueError("no calibration knots")
        m = max(2, max(len(kx) for kx, _ in knots), pad_to or 0)
        xs = np.zeros((len(knots), m), F32)
        ys = np.zeros((len(knots), m), F32)
        for i, (kx, ky) in enumerate(knots):
            kx = np.asarray(kx, F32).ravel()
            ky = np.asarray(ky, F32).ravel()
            if len(kx) == 0 or len(kx) != len(ky):
                raise ValueError(f"axis {i}: {len(kx)} x knots and {len(ky)} y knots")
            xs[i, : len(kx)] = kx
            ys[i, : len(ky)] = ky
            xs[i, len(kx):] = kx[-1]
            ys[i, len(ky):] = ky[-1]
        return cls(xs, ys)

    @classmethod
    def identity(cls, k: int) -> CalibrationTables:
        """η = clip(λ, 0, 1) = r: what an axis has before it is calibrated."""
        return cls(np.tile(np.array([[0.0, 1.0]], F32), (k, 1)), np.tile(np.array([[0.0, 1.0]], F32), (k, 1)))

    def apply(self, r: np.ndarray) -> np.ndarray:
        """η = iso(r), r of shape [N, K] (λ: see :func:`calibrate`); float32 operations in the graph's order."""
        r = np.asarray(r, dtype=F32)
        if r.ndim != 2 or r.shape[1] != self.k:
            raise ValueError(f"scores must be [N, {self.k}], got {r.shape}")
        x, y = self.x, self.y
        lo, hi = x[:, 0], x[:, -1]
        rc = np.minimum(np.maximum(r, lo), hi)  # [N, K]
        # segment j = number of knots x[1:] strictly below r (searchsorted left, minus one)
        seg = np.sum(x[None, :, 1:] < rc[:, :, None], axis=2)  # [N, K]
        kk = np.arange(self.k)[None, :]
        x_lo, x_hi = x[kk, seg], x[kk, seg + 1]
        y_lo, y_hi = y[kk, seg], y[kk, seg + 1]
        dx = x_hi - x_lo
        safe_dx = np.where(dx > 0, dx, F32(1.0))
        slope = np.where(dx > 0, (y_hi - y_lo) / safe_dx, F32(0.0)).astype(F32)
        eta: np.ndarray = (slope * (rc - x_lo) + y_lo).astype(F32)
        return eta


def calibrate(lam: npt.ArrayLike, tables: CalibrationTables) -> np.ndarray:
    """η = iso(λ), λ of shape [N, K]: each axis's table applied to the unclipped λ (no clip to [0, 1]).

    The tables are fitted on float32 λ (``a4d_edge.calibrate.fit_tables``), so their knots
    may lie outside [0, 1]; :meth:`CalibrationTables.apply` clamps to each axis's knot range.
    A table fitted on r = clip(λ, 0, 1) (every bundle made before graph contract
    ``a4d.fused/v2``) has its knots inside [0, 1], so for it ``calibrate(λ) ==
    apply(score(λ))`` bit for bit: clamping λ to [x_0, x_last] ⊂ [0, 1] is clip-then-clamp.
    """
    return tables.apply(np.asarray(lam, dtype=F32))


@dataclass(frozen=True)
class Prediction:
    """Everything the fused graph outputs, from the reference."""

    embedding: np.ndarray
    sim_pos: np.ndarray
    sim_neg: np.ndarray
    lam: np.ndarray
    prob: np.ndarray
    label: np.ndarray
    uncertain: np.ndarray


def predict(z: np.ndarray, axes: AxisSet, tables: CalibrationTables, tau: float) -> Prediction:
    """The full head from a raw (not yet normalised) image embedding."""
    if tables.k != axes.k:
        raise ValueError(f"{tables.k} calibration tables for {axes.k} axes")
    z = np.asarray(z, dtype=F32)
    if z.ndim != 2 or z.shape[1] != axes.dim:
        raise ValueError(f"embeddings must be [N, {axes.dim}], got {z.shape}")
    z = l2_normalize(z)
    sp, sn = similarities(z, axes)
    lam = project(z, axes)
    prob = calibrate(lam, tables)
    return Prediction(z, sp, sn, lam, prob, decide(lam), uncertain(prob, tau))


def expected_calibration_error(prob: npt.ArrayLike, label: npt.ArrayLike, bins: int = 10) -> float:
    """ECE with equal-width bins: Σ_b |B|/N · |mean(y) − mean(p)|."""
    prob = np.asarray(prob, dtype=np.float64).ravel()
    label = np.asarray(label, dtype=np.float64).ravel()
    if prob.shape != label.shape or prob.size == 0:
        raise ValueError("prob and label must be non-empty and the same size")
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(prob, edges[1:-1], right=True), 0, bins - 1)
    ece = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(label[m].mean() - prob[m].mean())
    return float(ece)
