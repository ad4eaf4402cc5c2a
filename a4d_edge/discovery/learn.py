"""Learning a new affordance axis from a few labelled crops: learners, calibration, the gate.

Why this shape: the robots send unit-norm image embeddings from the deployed encoder in
their uncertain messages, and the encoder never changes in discovery (frozen-vision), so
every update is only new axis endpoints — a small axis bundle under the same encoder
fingerprint. Two learners produce those endpoints:

- :class:`TextLearner` — the paper's: fine-tune only the text tower with the A4D loss on
  the new affordance's labels plus a small stratified replay of earlier affordances, then
  recompute every axis from the prompts. Needs a model with a text tower.
- :class:`PrototypeLearner` — no text tower at all: a linear rule ``w·z > t`` fitted on
  the embeddings, turned into endpoints whose λ reproduces that rule exactly (derivation
  at :func:`endpoints_for_rule`). Works for any encoder.

:func:`learn_affordance` fits the candidate on every labelled crop, makes out-of-sample
evidence by k-fold cross-fitting over objects, fits the isotonic table on the pooled
out-of-fold λ, and asks the gate (:mod:`a4d_edge.discovery.gate`) for a verdict with a
bound; it returns a :class:`Candidate`, and the caller builds and signs the bundle
(``a4d_edge.bundle.build``) only when it is accepted. Every λ, decision and η here comes from
``a4d_edge.method``. See ``docs/discovery.md``.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from a4d_edge.calibrate import fit_tables
from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.method import AxisSet, CalibrationTables, calibrate, decide, l2_normalize, project
from a4d_edge.vocabulary import AffordancePrompt

from .gate import (
    ACCEPTED,
    INSUFFICIENT,
    GateConfig,
    GateRecorder,
    acting_metrics,
    alpha_for_look,
    balanced_by_object,
    best_possible_lower_bound,
    cross_fitted_evidence,
    object_counts,
    paired_lower_bound,
    table_decides,
)
from .text_learner import TextFit, TextLearner, TextLearnerConfig  # noqa: F401 (TextFit: re-exported)

log = logging.getLogger("a4d_edge.discovery.learn")

F32 = np.float32
LEARNERS = ("text", "prototype")
PROTOTYPE_METHODS = ("centroid_unit", "centroid", "lda", "logreg")
THRESHOLDS = ("midpoint", "balanced")


# ---------------------------------------------------------------- labelled data

@dataclass
class LabelledSet:
    """One affordance's labelled crops: unit-norm embeddings [N, D], labels [N] in {0, 1}, object ids.

    Object ids matter because crops of one object are not independent: splits and folds
    never put the same object on both sides.
    """

    embeddings: np.ndarray
    labels: np.ndarray
    object_ids: list[str]

    def __post_init__(self) -> None:
        z = np.asarray(self.embeddings, dtype=F32)
        if z.ndim != 2:
            raise UserInputError(f"embeddings must be [N, D], got shape {z.shape}")
        y = np.asarray(self.labels).ravel()
        if y.size and not np.isin(y, (0, 1)).all():
            raise UserInputError("labels must be 0 or 1")
        ids = [str(o) for o in self.object_ids]
        if not (len(z) == len(y) == len(ids)):
            raise UserInputError(f"{len(z)} embeddings, {len(y)} labels and {len(ids)} object ids")
        if not np.isfinite(z).all():
            raise UserInputError("embeddings contain NaN or infinity")
        self.embeddings = l2_normalize(z) if len(z) else z
        self.labels = y.astype(np.int64)
        self.object_ids = ids

    @property
    def n(self) -> int:
        return len(self.labels)

    @property
    def n_pos(self) -> int:
        return int(self.labels.sum())

    @property
    def n_neg(self) -> int:
        return self.n - self.n_pos

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def subset(self, idx: np.ndarray | Sequence[int]) -> LabelledSet:
        idx = np.asarray(idx, dtype=np.int64)
        return LabelledSet(self.embeddings[idx], self.labels[idx], [self.object_ids[i] for i in idx])

    def concat(self, other: LabelledSet) -> LabelledSet:
        return LabelledSet(np.concatenate([self.embeddings, other.embeddings]),
                           np.concatenate([self.labels, other.labels]), self.object_ids + other.object_ids)


# What the peer hands over: every affordance's labelled crops (the new one, and the earlier
# ones for replay and for the gate's forgetting check).
Examples = Mapping[str, LabelledSet]


def labelled_sets(embeddings: np.ndarray, labels: np.ndarray, object_ids: Sequence[str],
                  names: Sequence[str]) -> dict[str, LabelledSet]:
    """Per-affordance sets from one label matrix [N, K] (−1 = not labelled for that affordance)."""
    y = np.asarray(labels)
    if y.ndim != 2 or y.shape[1] != len(names) or y.shape[0] != len(embeddings):
        raise UserInputError(f"labels must be [N={len(embeddings)}, K={len(names)}], got {y.shape}")
    out = {}
    for k, n in enumerate(names):
        m = y[:, k] >= 0
        ids = [o for o, keep in zip(object_ids, m, strict=True) if keep]
        out[n] = LabelledSet(np.asarray(embeddings)[m], y[m, k], ids)
    return out


def _object_labels(labels: np.ndarray, object_ids: Sequence[str]) -> dict[str, int]:
    """Each object's label for stratifying: the majority of its crops (ties count as 1)."""
    tally: dict[str, list[int]] = {}
    for y, o in zip(labels, object_ids, strict=True):
        tally.setdefault(str(o), [0, 0])[int(y)] += 1
    return {o: int(c[1] >= c[0]) for o, c in tally.items()}


def stratified_split(labels: np.ndarray, object_ids: Sequence[str], held_out_fraction: float,
                     seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) sample indices: split by object, stratified by label.

    In each class, ``round(fraction · objects)`` objects are held out, at least one and at
    most all but one when the class has two or more objects (a class with one object stays
    in training). Deterministic in ``seed``.
    """
    if not 0.0 < held_out_fraction < 1.0:
        raise ConfigError(f"held_out_fraction must lie in (0, 1), got {held_out_fraction}")
    labels = np.asarray(labels).ravel()
    obj_label = _object_labels(labels, object_ids)
    rng = np.random.default_rng(seed)
    held_objects: set[str] = set()
    for c in (0, 1):
        objs = sorted(o for o, y in obj_label.items() if y == c)
        if len(objs) < 2:
            continue
        k = int(round(held_out_fraction * len(objs)))
        k = min(max(k, 1), len(objs) - 1)
        perm = rng.permutation(len(objs))
        held_objects.update(objs[i] for i in perm[:k])
    held = np.array([i for i, o in enumerate(object_ids) if str(o) in held_objects], dtype=np.int64)
    train = np.array([i for i, o in enumerate(object_ids) if str(o) not in held_objects], dtype=np.int64)
    return train, held


def object_folds(labels: np.ndarray, object_ids: Sequence[str], folds: int, seed: int) -> np.ndarray:
    """Fold id per sample for cross-fitting: objects dealt round-robin per class after a shuffle."""
    if folds < 2:
        raise ConfigError(f"cross-fitting needs at least 2 folds, got {folds}")
    obj_label = _object_labels(np.asarray(labels).ravel(), object_ids)
    rng = np.random.default_rng(seed)
    fold_of: dict[str, int] = {}
    start = 0
    for c in (0, 1):
        objs = sorted(o for o, y in obj_label.items() if y == c)
        for j, i in enumerate(rng.permutation(len(objs))):
            fold_of[objs[i]] = (start + j) % folds
        start = (start + len(objs)) % folds  # the next class continues where this one stopped
    return np.array([fold_of[str(o)] for o in object_ids], dtype=np.int64)


def stratified_sample(labels: np.ndarray, object_ids: Sequence[str], n: int, seed: int,
                      balance: str = "equal") -> np.ndarray:
    """Indices of ``n`` crops from ``n`` distinct objects, stratified by label.

    ``balance="equal"``: half positives, half negatives (as far as the classes allow; the
    paper's "stratified few-shot" updates). ``"proportional"``: the classes' own ratio, at
    least one of each when both exist.
    """
    if balance not in ("equal", "proportional"):
        raise ConfigError(f"balance must be 'equal' or 'proportional', got {balance!r}")
    labels = np.asarray(labels).ravel()
    rng = np.random.default_rng(seed)
    obj_label = _object_labels(labels, object_ids)
    by_obj: dict[str, list[int]] = {}
    for i, o in enumerate(object_ids):
        by_obj.setdefault(str(o), []).append(i)
    pools = {c: sorted(o for o, y in obj_label.items() if y == c) for c in (0, 1)}
    avail = {c: len(pools[c]) for c in (0, 1)}
    n = min(n, avail[0] + avail[1])
    if balance == "equal":
        want1 = min(avail[1], (n + 1) // 2)
    else:
        frac = avail[1] / max(1, avail[0] + avail[1])
        want1 = min(avail[1], max(1 if avail[1] else 0, int(round(frac * n))))
    want0 = min(avail[0], n - want1)
    want1 = min(avail[1], n - want0)
    out = []
    for c, k in ((0, want0), (1, want1)):
        for j in rng.permutation(avail[c])[:k]:
            crops = [i for i in by_obj[pools[c][j]] if labels[i] == c] or by_obj[pools[c][j]]
            out.append(crops[int(rng.integers(len(crops)))])
    return np.array(sorted(out), dtype=np.int64)


# ---------------------------------------------------------------- metrics

def decision_metrics(pred: np.ndarray, labels: np.ndarray) -> dict:
    """Accuracy and balanced accuracy (mean of the per-class recalls over the classes present)."""
    pred = np.asarray(pred).astype(bool).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    n = int(y.size)
    if n == 0:
        return {"n": 0, "n_pos": 0, "accuracy": None, "balanced_accuracy": None, "tpr": None, "tnr": None}
    tpr = float((pred[y]).mean()) if y.any() else None
    tnr = float((~pred[~y]).mean()) if (~y).any() else None
    recalls = [r for r in (tpr, tnr) if r is not None]
    return {"n": n, "n_pos": int(y.sum()), "accuracy": float((pred == y).mean()),
            "balanced_accuracy": float(np.mean(recalls)), "tpr": tpr, "tnr": tnr}


def constant_guess(labels: np.ndarray) -> dict:
    """The better of always-0 / always-1 by accuracy, chosen on ``labels`` themselves."""
    y = np.asarray(labels).astype(int).ravel()
    value = int(y.mean() >= 0.5) if y.size else 0
    m = decision_metrics(np.full(y.shape, bool(value)), y)
    m["value"] = value
    return m


def axis_metrics(axes: AxisSet, name: str, data: LabelledSet) -> dict:
    """Decision metrics of one axis (λ > ½, from ``a4d_edge.method``) on labelled crops."""
    k = axes.names.index(name)
    lam = project(data.embeddings, axes)[:, k]
    return decision_metrics(decide(lam), data.labels)


# ---------------------------------------------------------------- prototype learner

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


# ---------------------------------------------------------------- calibration

def table_row(tables: CalibrationTables, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis's knots with the padding (repeats of the last knot) removed."""
    x, y = tables.x[k], tables.y[k]
    m = len(x)
    while m > 2 and x[m - 1] == x[m - 2] and y[m - 1] == y[m - 2]:
        m -= 1
    return x[:m].copy(), y[:m].copy()


# ---------------------------------------------------------------- orchestration

@dataclass
class LearnConfig:
    """``[learn]`` of the discovery peer: which learner, how many labels, calibration, gate."""

    learner: str = "prototype"          # "text" (the paper's; needs a text tower) or "prototype" (any encoder)
    min_labels: int = 16                # labels of the new affordance before learning is tried (saturates near 16)
    calibration_min_samples: int = 8    # fewer scores (or one class): the axis keeps its previous table
    seed: int = 0
    prototype: PrototypeConfig = field(default_factory=PrototypeConfig)
    text: TextLearnerConfig = field(default_factory=TextLearnerConfig)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ConfigError(f"learn.learner {self.learner!r}; expected one of {LEARNERS}")
        if self.min_labels < 2 or self.calibration_min_samples < 2:
            raise ConfigError("learn.min_labels ≥ 2 and learn.calibration_min_samples ≥ 2")


@dataclass
class Candidate:
    """A learned update and the gate's verdict on it; the peer signs a bundle only when ``accepted``.

    ``verdict``: ``accepted``, ``rejected`` (a look at this affordance was spent) or
    ``insufficient_evidence`` (nothing was tested: the labelled objects cannot show enough).
    """

    name: str
    learner: str
    verdict: str
    reasons: list[str]
    axes: AxisSet | None = None
    tables: CalibrationTables | None = None
    prompts: list[AffordancePrompt] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    model: Any = None   # text learner: the model with the updated text tower (adopt it on acceptance)
    log: dict = field(default_factory=dict)  # the learner's full training log (per-step losses)
    evidence: str = ""  # one line for people: verdict, counts, figure and bound

    @property
    def accepted(self) -> bool:
        return self.verdict == ACCEPTED

    def bundle_kwargs(self) -> dict:
        """Arguments for ``a4d_edge.bundle.build`` (add fingerprint, version, key, lineage)."""
        if self.axes is None or self.tables is None:
            raise UserInputError(f"candidate for {self.name} has no axes ({'; '.join(self.reasons)})")
        return {"axes": self.axes, "tables": self.tables, "prompts": list(self.prompts),
                "calibration": self.calibration, "extra": {"discovery": self.figures}}


def replace_axis(axes: AxisSet | None, row: AxisSet) -> AxisSet:
    """``axes`` with the rows of ``row`` replaced (same name) or appended (new name)."""
    if axes is None:
        return row
    if row.dim != axes.dim:
        raise UserInputError(f"new axis is {row.dim}-D, the bundle's are {axes.dim}-D")
    names, pos, neg = list(axes.names), axes.axis_pos.copy(), axes.axis_neg.copy()
    for i, n in enumerate(row.names):
        if n in names:
            k = names.index(n)
            pos[k], neg[k] = row.axis_pos[i], row.axis_neg[i]
        else:
            names.append(n)
            pos = np.vstack([pos, row.axis_pos[i:i + 1]])
            neg = np.vstack([neg, row.axis_neg[i:i + 1]])
    return AxisSet(tuple(names), pos, neg)


def replace_tables(names: Sequence[str], tables: CalibrationTables | None, tables_names: Sequence[str],
                   rows: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> CalibrationTables:
    """Tables for ``names``: ``rows`` where given, else the row of ``tables`` (by name), else identity."""
    have = list(tables_names)
    knots = []
    for n in names:
        if n in rows:
            knots.append(rows[n])
        elif tables is not None and n in have:
            knots.append(table_row(tables, have.index(n)))
        else:
            knots.append((np.array([0.0, 1.0], F32), np.array([0.0, 1.0], F32)))
    return CalibrationTables.from_knots(knots)


def fit_row(lam: np.ndarray, y: np.ndarray, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """One isotonic row fitted on float32 λ (``a4d_edge.calibrate.fit_tables``)."""
    t, _ = fit_tables(np.asarray(lam, F32)[:, None], np.asarray(y, F32)[:, None], np.ones((len(lam), 1), bool),
                      min_samples=min_samples)
    return table_row(t, 0)


def _eta(axes: AxisSet, tables: CalibrationTables, name: str, z: np.ndarray) -> np.ndarray:
    """η of one axis for embeddings ``z``, through the reference (``a4d_edge.method``)."""
    k = axes.names.index(name)
    return calibrate(project(z, axes), tables)[:, k]


def _axes_equal(a: AxisSet, b: AxisSet, name: str) -> bool:
    i, j = a.names.index(name), b.names.index(name)
    return bool(np.array_equal(a.axis_pos[i], b.axis_pos[j]) and np.array_equal(a.axis_neg[i], b.axis_neg[j]))


def learn_affordance(name: str, examples: Examples, *, config: LearnConfig | None = None,
                     previous_axes: AxisSet | None = None, previous_tables: CalibrationTables | None = None,
                     previous_prompts: Sequence[AffordancePrompt] | None = None,
                     prompt: AffordancePrompt | None = None, backbone=None,
                     zero_shot_axes: AxisSet | None = None, fixed_axes: Collection[str] = (),
                     tau: float = 0.1, look: int = 1, audit: Examples | None = None) -> Candidate:
    """Labelled crops → learner → cross-fitted evidence → calibration → gate → :class:`Candidate`.

    ``examples``: every affordance's labelled crops (the store's, as arrays); ``audit``: the
    labelled crops the robots forwarded at random while confident (unbiased; a refit is
    judged on them when they hold ``gate.min_objects_per_class`` objects of each class).
    ``look``: which look at this affordance this is (the gate's level halves with each);
    ``tau``: the τ the robots decide with. ``fixed_axes`` (text learner): axes whose
    endpoints are carried over unchanged. See :mod:`a4d_edge.discovery.gate`.
    """
    cfg = config or LearnConfig()
    g = cfg.gate
    audit = audit or {}
    if name not in examples and name not in audit:
        raise UserInputError(f"no labelled crops for {name!r}")
    prompts = _prompts(previous_axes, previous_prompts, name, prompt)
    if previous_tables is not None and previous_axes is not None and previous_tables.k != previous_axes.k:
        raise UserInputError(f"{previous_tables.k} previous tables for {previous_axes.k} previous axes")
    refit = previous_axes is not None and name in previous_axes.names
    own = examples.get(name)
    aud = audit.get(name)
    aud_counts = object_counts(aud.labels, aud.object_ids) if aud is not None and aud.n else (0, 0)
    judge_on_audit = refit and own is not None and own.n > 0 and min(aud_counts) >= g.min_objects_per_class
    if judge_on_audit:
        assert own is not None and aud is not None
        data = own
    else:  # every labelled crop is evidence, cross-fitted
        parts = [s for s in (own, aud) if s is not None and s.n]
        data = parts[0] if len(parts) == 1 else parts[0].concat(parts[1])
    if previous_axes is not None and data.n and data.dim != previous_axes.dim:
        raise UserInputError(f"embeddings are {data.dim}-D, the previous bundle's axes {previous_axes.dim}-D")
    alpha = alpha_for_look(g.alpha, max(1, look))
    needed = 0.5 + g.margin
    n1, n0 = object_counts(data.labels, data.object_ids)
    rec = GateRecorder(name, g, look)
    counts = {"crops": data.n, "positive_crops": data.n_pos, "pos_objects": n1, "neg_objects": n0,
              "judged_on": "audited crops" if judge_on_audit else "cross-fitted labelled crops",
              "audit_objects": list(aud_counts)}
    rec.per[name] = {"evidence": counts, "bound_needed": needed, "alpha": alpha}
    base_fig = {"learner": cfg.learner, "labels": {"n": data.n, "n_pos": data.n_pos}}
    short = []
    if data.n < max(cfg.min_labels, g.min_labels):
        short.append(f"{data.n} labels, learning needs {max(cfg.min_labels, g.min_labels)}")
    if min(n1, n0) < g.min_objects_per_class:
        short.append(f"{n1} objects with a positive label and {n0} with a negative one: "
                     f"the gate needs {g.min_objects_per_class} of each")
    elif not refit and (best := best_possible_lower_bound(n1, n0, alpha)) < needed:
        short.append(f"even a candidate right on all {n1}+{n0} objects would have a lower bound of {best:.3f} "
                     f"at α={alpha:.4g}; the gate needs {needed:.3f}")
    if short:
        for s in short:
            rec.check(name, "evidence", False, s, pos_objects=n1, neg_objects=n0)
        res = rec.result(INSUFFICIENT)
        res.reasons = [f"insufficient_evidence: {name}: {s}" for s in short]
        return Candidate(name, cfg.learner, INSUFFICIENT, res.reasons, prompts=prompts,
                         figures={**base_fig, "gate": res.figures()}, evidence=res.evidence_line())

    # -- the learner: a fit on every labelled crop is the candidate; folds give the evidence
    others: dict[str, LabelledSet] = {}   # text learner: the other affordances' replay parts
    held: dict[str, LabelledSet] = {}     # and their forgetting-check parts
    for a, ex in examples.items():
        if a != name and ex.n >= 2:
            tr, ho = stratified_split(ex.labels, ex.object_ids, g.held_out_fraction, cfg.seed)
            others[a], held[a] = ex.subset(tr), ex.subset(ho)
    model = None
    learner: AxisLearner
    if cfg.learner == "prototype":
        learner = PrototypeLearner(cfg.prototype, zero_shot=zero_shot_axes)
        row, rule = learner.fit_axis_and_rule(name, data)
        axes = replace_axis(previous_axes, row)
        tlog: dict = {"learner": "prototype", "method": cfg.prototype.method, "threshold": cfg.prototype.threshold,
                      "rule": {"t": rule.t, "h": rule.h, "w_norm": float(np.linalg.norm(rule.w))},
                      "examples": {name: {"n": data.n, "n_pos": data.n_pos}}}
    else:
        if backbone is None:
            raise UserInputError("learner 'text' needs the backbone with its text tower")
        learner = TextLearner(backbone, prompts, cfg.text, replay=others)
        fit = learner.fit(name, data)
        axes, tlog, model = fit.axes, fit.log, fit.model
        for a in fixed_axes:
            if previous_axes is not None and a in previous_axes.names and a != name:
                axes = replace_axis(axes, previous_axes.select([a]))

    def fit_lambda(idx: np.ndarray, _y: np.ndarray):
        ax = learner.fit_axis(name, data.subset(idx))
        return lambda z: project(z, ax)[:, ax.names.index(name)]

    def fit_table(lam: np.ndarray, y: np.ndarray) -> CalibrationTables:
        return CalibrationTables.from_knots([fit_row(lam, y, cfg.calibration_min_samples)])

    ev = cross_fitted_evidence(fit_lambda, fit_table, data.embeddings, data.labels, data.object_ids, g.folds,
                               cfg.seed)
    rows = {name: fit_row(ev.lam, ev.labels, cfg.calibration_min_samples)}
    notes = {name: f"isotonic on λ, {ev.note}"}
    if cfg.learner == "text":  # refit the tables of the text axes that moved (held-out crops of both classes)
        for a in axes.names:
            if previous_axes is not None and a in previous_axes.names and _axes_equal(axes, previous_axes, a):
                continue  # bit for bit the running axis (the tokens update leaves other prompts alone): keep its table
            if a != name and a not in fixed_axes and a in held and held[a].n >= cfg.calibration_min_samples \
                    and held[a].n_pos and held[a].n_neg:
                lam_a = project(held[a].embeddings, axes)[:, axes.names.index(a)]
                rows[a] = fit_row(lam_a, held[a].labels, cfg.calibration_min_samples)
                notes[a] = f"isotonic on λ of {held[a].n} held-out crops"
    prev_names = [] if previous_axes is None else list(previous_axes.names)
    tables = replace_tables(axes.names, previous_tables, prev_names, rows)
    k = axes.names.index(name)

    # -- the verdict on the changed affordance: what robots act on, with its bound
    ok, how = table_decides(table_row(tables, k)[1], tau)
    rec.check(name, "never_decides", ok, how)
    if judge_on_audit:  # a refit judged on crops the robots forwarded at random, never trained on
        assert aud is not None
        z_eval, y_eval, oid_eval = aud.embeddings, aud.labels, aud.object_ids
        eta_new = _eta(axes, tables, name, z_eval)
        rec.per[name]["evidence"]["judged_on"] = (f"{aud.n} audited crops of {aud_counts[0]}+{aud_counts[1]} "
                                                  "objects the candidate never saw")
    else:  # every crop judged by a learner and a table that never saw its object
        z_eval, y_eval, oid_eval = data.embeddings[ev.index], ev.labels, ev.object_ids
        eta_new = ev.eta
    # the figures are measured even for a table that cannot decide: a person reads why it failed
    act = acting_metrics(eta_new, y_eval, oid_eval, tau, alpha)
    fig = rec.per[name]
    fig.update({"n": act["n"], "n_pos": act["n_pos"], "acting": act, "evidence_note": ev.note,
                "after": {"balanced_accuracy": act["balanced_accuracy"], "coverage": act["coverage"]}})
    if ok:  # a table that cannot decide has failed this already
        rec.check(name, "never_decides", act["coverage"] >= g.min_coverage,
                  f"decides {act['decided']} of {act['n']} held-out crops (coverage {act['coverage']:.2f}; "
                  f"needs {g.min_coverage:.2f})", value=act["coverage"], limit=g.min_coverage)
    if zero_shot_axes is not None and name in zero_shot_axes.names:
        zs = project(z_eval, zero_shot_axes)
        fig["zero_shot"] = balanced_by_object(decide(zs[:, zero_shot_axes.names.index(name)]) == y_eval.astype(bool),
                                             y_eval, oid_eval)
    if refit:
        assert previous_axes is not None and previous_tables is not None
        eta_old = _eta(previous_axes, previous_tables, name, z_eval)
        paired = paired_lower_bound((eta_new > F32(0.5)) == y_eval.astype(bool),
                                    (eta_old > F32(0.5)) == y_eval.astype(bool), y_eval, oid_eval, alpha,
                                    g.bootstrap, cfg.seed)
        fig["paired"] = paired
        before = balanced_by_object((eta_old > F32(0.5)) == y_eval.astype(bool), y_eval, oid_eval)
        fig["before"], fig["before_source"] = before, "the running axis (paired, same objects)"
        fig["delta_points"] = _pts(paired["delta"])
        rec.check(name, "paired_gain", paired["lower"] is not None and paired["lower"] > 0,
                  f"balanced accuracy {_signed_pts(paired['delta'])} points vs the running axis on the same "
                  f"objects, lower bound {_signed_pts(paired['lower'])} at α={alpha:.4g} (needs > 0)",
                  value=paired["lower"], limit=0.0)
    else:
        fig["before"] = {"balanced_accuracy": 0.5}
        fig["before_source"] = "best constant guess: the running bundle has no axis for it"
        fig["delta_points"] = _pts(None if act["balanced_accuracy"] is None else act["balanced_accuracy"] - 0.5)
        lower = act["lower"]
        rec.check(name, "bound", lower is not None and lower >= needed,
                  f"balanced accuracy lower bound {_fmt(lower)} at α={alpha:.4g} over "
                  f"{act['pos_objects']}+{act['neg_objects']} objects (needs ≥ {needed:.3f}: the constant "
                  f"guess 0.5 + margin {g.margin})", value=lower, limit=needed)
        rec.check(name, "point", (act["balanced_accuracy"] or 0.0) >= g.min_balanced_accuracy,
                  f"balanced accuracy {_fmt(act['balanced_accuracy'])} (needs ≥ {g.min_balanced_accuracy})",
                  value=act["balanced_accuracy"], limit=g.min_balanced_accuracy)

    # -- nothing else may get worse: every axis the update moved, paired on its own held-out crops
    if previous_axes is not None:
        for a in previous_axes.names:
            if a not in axes.names:
                rec.check(a, "present", False, "the candidate drops this axis")
                continue
            if a == name:
                continue
            same_axis = _axes_equal(axes, previous_axes, a)
            new_row = table_row(tables, axes.names.index(a))
            same_table = previous_tables is not None and all(
                np.array_equal(u, v) for u, v in zip(new_row, table_row(previous_tables, previous_axes.names.index(a)),
                                                      strict=True))
            if same_axis and same_table:  # bit for bit what the robots run: its figure, nothing to check
                ex_a = examples.get(a)
                if ex_a is not None and ex_a.n:
                    fig_a = balanced_by_object(
                        (_eta(axes, tables, a, ex_a.embeddings) > F32(0.5)) == ex_a.labels.astype(bool), ex_a.labels,
                        ex_a.object_ids)
                    rec.per[a] = {"n": ex_a.n, "n_pos": ex_a.n_pos, "before": fig_a, "after": fig_a,
                                  "delta_points": 0.0, "before_source": "the running axis (unchanged, bit for bit)"}
                continue
            held_a = held.get(a)
            if held_a is None or not held_a.n_pos or not held_a.n_neg:
                rec.check(a, "forgetting", False, "this axis moved and there are no held-out crops of both classes "
                          "to show it did not get worse")
                continue
            y_a = held_a.labels.astype(bool)
            new_ok = (_eta(axes, tables, a, held_a.embeddings) > F32(0.5)) == y_a
            old_ok = (_eta(previous_axes, previous_tables or CalibrationTables.identity(previous_axes.k), a,
                           held_a.embeddings) > F32(0.5)) == y_a
            p = paired_lower_bound(new_ok, old_ok, held_a.labels, held_a.object_ids, alpha, g.bootstrap, cfg.seed)
            rec.per[a] = {"n": held_a.n, "n_pos": held_a.n_pos, "paired": p,
                          "before": balanced_by_object(old_ok, held_a.labels, held_a.object_ids),
                          "after": balanced_by_object(new_ok, held_a.labels, held_a.object_ids),
                          "before_source": "the running axis (paired, same objects)",
                          "delta_points": _pts(p["delta"])}
            lim = -g.max_drop_points / 100.0
            rec.check(a, "forgetting", p["lower"] is not None and p["lower"] >= lim,
                      f"balanced accuracy {_signed_pts(p['delta'])} points, lower bound {_signed_pts(p['lower'])} "
                      f"(may lose at most {g.max_drop_points} points)", value=p["lower"], limit=lim)
    res = rec.result()
    res.per_affordance.setdefault(name, {})["metric"] = "balanced_accuracy"
    figures = {**base_fig, "gate": {**res.figures(), "metric": "balanced_accuracy"}, "calibration": notes,
               "training": _summary(tlog)}
    line = res.evidence_line()
    log.info("candidate for %s (%s learner): %s", name, learner.kind, line)
    calibration = {"method": "isotonic", "input": "lambda", "fit": "cross-fitted labelled crops of the discovery store",
                   "notes": notes}
    return Candidate(name, learner.kind, res.verdict, res.reasons, axes, tables, prompts, figures, calibration,
                     model, tlog, evidence=line)


def _pts(x: float | None) -> float | None:
    return None if x is None else round(100.0 * x, 3)


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _signed_pts(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f}"


def _prompts(previous_axes: AxisSet | None, previous_prompts: Sequence[AffordancePrompt] | None, name: str,
             prompt: AffordancePrompt | None) -> list[AffordancePrompt]:
    if previous_prompts is not None:
        prompts = list(previous_prompts)
        if previous_axes is not None and [p.name for p in prompts] != list(previous_axes.names):
            raise UserInputError("previous prompts must name the previous axes in order")
    elif previous_axes is not None:
        prompts = [AffordancePrompt.default(n) for n in previous_axes.names]
    else:
        prompts = []
    new = prompt or AffordancePrompt.default(name)
    if new.name != name:
        raise UserInputError(f"prompt is for {new.name!r}, not {name!r}")
    names = [p.name for p in prompts]
    if name in names:
        if prompt is not None:
            prompts[names.index(name)] = prompt
    else:
        prompts.append(new)
    return prompts


def _summary(tlog: dict) -> dict:
    """The training log without the per-step losses (those stay in the candidate's log)."""
    out = {k: v for k, v in tlog.items() if k != "loss"}
    if "loss" in tlog:
        out["loss_steps"] = len(tlog["loss"])
    return out
