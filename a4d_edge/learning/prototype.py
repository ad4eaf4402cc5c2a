"""The ``prototype`` learner: endpoints of a new axis from labelled embeddings alone (no text tower).

A linear rule ``w·z > t`` is fitted on the unit embeddings (class centroids, shrinkage
LDA or logistic regression) and turned into endpoints whose λ reproduces that rule
exactly (derivation at :func:`endpoints_for_rule`). Works for any encoder. Every λ
comes from ``a4d_edge.method``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.method import AxisSet, l2_normalize
from a4d_edge.metrics import decision_metrics

from .data import LabelledSet

F32 = np.float32
PROTOTYPE_METHODS = ("centroid_unit", "centroid", "lda", "logreg")
THRESHOLDS = ("midpoint", "balanced")


@dataclass
class PrototypeConfig:
    """The prototype learner (no text tower). ``method``:

    - ``centroid_unit``: z_a, z_ā = normalised class means (a cosine nearest-centroid rule);
    - ``centroid``: raw class means as endpoints (Euclidean nearest centroid, λ = 0/1 at the means);
    - ``lda``: shrinkage LDA direction (Ledoit–Wolf unless ``lda_shrinkage`` is set), equal priors;
    - ``logreg``: L2 logistic regression with balanced class weights (``logreg_c``).

    ``threshold`` (centroid/lda): ``midpoint`` of the projected class means, or ``balanced``
    (best training balanced accuracy, ties broken towards the midpoint). ``prior_strength``
    κ shrinks the direction toward a zero-shot text axis with weight κ / (κ + n).

    Default ``logreg`` (C = 10): over 20 draws each of 8/16/32 labels it was best or within
    0.01 of the best balanced accuracy on the default encoder's containable, traversable
    and openable crops and on the tests' synthetic embeddings; the plain normalised
    centroids were 0.01–0.02 lower at 16 labels (measure again with
    :func:`a4d_edge.discovery.fewshot.measure_fewshot` for another encoder).
    """

    method: str = "logreg"
    threshold: str = "midpoint"
    prior_strength: float = 0.0
    lda_shrinkage: float | None = None
    logreg_c: float = 10.0

    def __post_init__(self) -> None:
        if self.method not in PROTOTYPE_METHODS:
            raise ConfigError(f"prototype.method {self.method!r}; expected one of {PROTOTYPE_METHODS}")
        if self.threshold not in THRESHOLDS:
            raise ConfigError(f"prototype.threshold {self.threshold!r}; expected one of {THRESHOLDS}")
        if self.prior_strength < 0 or self.logreg_c <= 0:
            raise ConfigError("prototype.prior_strength must be ≥ 0 and logreg_c > 0")
        if self.lda_shrinkage is not None and not 0.0 <= self.lda_shrinkage <= 1.0:
            raise ConfigError(f"prototype.lda_shrinkage must lie in [0, 1], got {self.lda_shrinkage}")


@dataclass(frozen=True)
class LinearRule:
    """The decision ``w·z > t`` on unit embeddings, and the λ scale ``h`` (λ = ½ + (w·z − t) / 2h)."""

    w: np.ndarray  # [D] float64
    t: float
    h: float
    anchor: np.ndarray  # [D] float64: where the endpoints sit across w (does not change λ)

    def decision_function(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, np.float64) @ self.w - self.t

    def expected_lambda(self, z: np.ndarray) -> np.ndarray:
        return 0.5 + self.decision_function(z) / (2.0 * self.h)


def endpoints_for_rule(w: np.ndarray, t: float, h: float, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Endpoints (z_a, z_ā) whose λ = ⟨z − z_ā, u⟩/‖u‖² reproduces ``w·z > t`` exactly.

    Take u = c·w. Then λ(z) = (w·z − w·z_ā) / (c‖w‖²). Put the antonym end where w·z_ā =
    t − h and choose c = 2h/‖w‖²: λ(z) = (w·z − t + h) / 2h = ½ + (w·z − t)/2h, so λ > ½ ⇔
    w·z > t, λ = 0 at w·z = t − h and 1 at t + h. The component of z_ā across w is free
    (it cancels in λ); we take it from ``anchor`` so the endpoints stay near the data:
    z_ā = anchor + ((t − h) − w·anchor)/‖w‖² · w, z_a = z_ā + u. Endpoints need not be unit
    norm: ``method.AxisSet`` and the graph use them as given.
    """
    w = np.asarray(w, np.float64)
    ww = float(w @ w)
    if not (ww > 0 and h > 0 and np.isfinite(ww) and np.isfinite(t)):
        raise ValueError("a rule needs a non-zero direction and a positive scale")
    a = np.asarray(anchor, np.float64)
    neg = a + ((t - h) - float(w @ a)) / ww * w
    pos = neg + (2.0 * h / ww) * w
    return pos.astype(F32), neg.astype(F32)


class AxisLearner(Protocol):
    """What cross-fitted calibration needs from a learner: one axis from one labelled set."""

    kind: str

    def fit_axis(self, name: str, data: LabelledSet) -> AxisSet: ...


class PrototypeLearner:
    """Endpoints from labelled embeddings alone (see :class:`PrototypeConfig`)."""

    kind = "prototype"

    def __init__(self, config: PrototypeConfig | None = None, zero_shot: AxisSet | None = None):
        self.config = config or PrototypeConfig()
        self.zero_shot = zero_shot

    def fit_rule(self, data: LabelledSet, name: str | None = None) -> LinearRule:
        """The linear rule for ``data`` (both classes needed)."""
        if data.n_pos < 1 or data.n_neg < 1:
            raise UserInputError(f"the prototype learner needs both classes, got {data.n_pos} positive "
                                 f"and {data.n_neg} negative")
        cfg = self.config
        z = data.embeddings.astype(np.float64)
        y = data.labels.astype(bool)
        mu1, mu0 = z[y].mean(0), z[~y].mean(0)
        if cfg.method == "centroid_unit":
            p, q = mu1 / max(np.linalg.norm(mu1), 1e-12), mu0 / max(np.linalg.norm(mu0), 1e-12)
            w = p - q
            t = 0.5 * float(p @ p - q @ q)
            return LinearRule(w, t, 0.5 * float(w @ w), 0.5 * (p + q))
        if cfg.method == "centroid":
            w = mu1 - mu0
        elif cfg.method == "lda":
            w = self._lda_direction(z, y, mu1, mu0)
        else:
            w, t_lr = self._logreg(z, y)
        w = self._shrink(w, name, data.n)
        if not np.linalg.norm(w) > 1e-12:  # the embeddings do not tell the classes apart at all (collapsed):
            w = mu1 - mu0 if np.linalg.norm(mu1 - mu0) > 1e-12 else np.eye(len(mu1))[0]  # any axis; λ is constant
        if cfg.method == "logreg" and cfg.prior_strength == 0:
            t = t_lr
        else:
            t = self._threshold(z @ w, y, float(w @ (mu0 + mu1)) / 2)
        p1, p0 = float(mu1 @ w), float(mu0 @ w)
        h = max(p1 - t, t - p0)
        if not h > 0:
            h = float(np.std(z @ w)) or 1e-3
        return LinearRule(w, float(t), float(h), 0.5 * (mu0 + mu1))

    def fit_axis(self, name: str, data: LabelledSet) -> AxisSet:
        return self.fit_axis_and_rule(name, data)[0]

    def fit_axis_and_rule(self, name: str, data: LabelledSet) -> tuple[AxisSet, LinearRule]:
        rule = self.fit_rule(data, name)
        if self.config.method == "centroid_unit":
            z = data.embeddings.astype(np.float64)
            y = data.labels.astype(bool)
            pos, neg = l2_normalize(z[y].mean(0)[None]), l2_normalize(z[~y].mean(0)[None])
            return AxisSet((name,), pos, neg), rule
        pos, neg = endpoints_for_rule(rule.w, rule.t, rule.h, rule.anchor)
        return AxisSet((name,), pos[None], neg[None]), rule

    # -- pieces

    def _lda_direction(self, z, y, mu1, mu0) -> np.ndarray:
        n, d = z.shape
        if n <= 2:
            return mu1 - mu0
        xc = np.where(y[:, None], z - mu1, z - mu0)
        cov = xc.T @ xc / max(n - 2, 1)
        alpha = self.config.lda_shrinkage
        if alpha is None:
            from sklearn.covariance import ledoit_wolf_shrinkage

            alpha = float(ledoit_wolf_shrinkage(xc, assume_centered=True))
        nu = float(np.trace(cov)) / d
        reg = (1.0 - alpha) * cov + alpha * max(nu, 1e-12) * np.eye(d)
        return np.linalg.solve(reg, mu1 - mu0)

    def _logreg(self, z, y) -> tuple[np.ndarray, float]:
        from sklearn.linear_model import LogisticRegression

        m = LogisticRegression(C=self.config.logreg_c, class_weight="balanced", max_iter=2000)
        m.fit(z, y.astype(int))
        return m.coef_[0].astype(np.float64), -float(m.intercept_[0])

    def _shrink(self, w: np.ndarray, name: str | None, n: int) -> np.ndarray:
        k = self.config.prior_strength
        zs = self.zero_shot
        if k <= 0 or zs is None or name is None or name not in zs.names:
            return w
        u0 = zs.direction[zs.names.index(name)].astype(np.float64)
        beta = k / (k + n)
        w_hat = w / max(np.linalg.norm(w), 1e-12)
        return (1 - beta) * w_hat + beta * u0 / max(np.linalg.norm(u0), 1e-12)

    def _threshold(self, s: np.ndarray, y: np.ndarray, midpoint: float) -> float:
        if self.config.threshold == "midpoint":
            return midpoint
        order = np.sort(np.unique(s))
        cuts = np.concatenate([[order[0] - 1e-6], (order[:-1] + order[1:]) / 2, [order[-1] + 1e-6]])
        best, best_t = -1.0, midpoint
        for c in cuts:
            ba = decision_metrics(s > c, y)["balanced_accuracy"]
            if ba > best + 1e-12 or (abs(ba - best) <= 1e-12 and abs(c - midpoint) < abs(best_t - midpoint)):
                best, best_t = ba, float(c)
        return best_t
