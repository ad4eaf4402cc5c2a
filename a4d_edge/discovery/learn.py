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

Then :func:`fit_calibration` fits the isotonic tables (cross-fitted when labels are few)
and the :class:`Gate` compares the candidate with the previous bundle on held-out crops.
:func:`learn_affordance` runs it all and returns a :class:`Candidate`; the caller builds
and signs the bundle (``a4d_edge.bundle.build``). Every λ, decision and η here comes from
``a4d_edge.method``. See ``docs/discovery.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from a4d_edge.calibrate import fit_tables
from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.method import AxisSet, CalibrationTables, decide, expected_calibration_error, l2_normalize, project, score
from a4d_edge.vocabulary import AffordancePrompt

log = logging.getLogger("a4d_edge.discovery.learn")

F32 = np.float32
LEARNERS = ("text", "prototype")
PROTOTYPE_METHODS = ("centroid_unit", "centroid", "lda", "logreg")
THRESHOLDS = ("midpoint", "balanced")
GATE_METRICS = ("accuracy", "balanced_accuracy")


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
        rule = self.fit_rule(data, name)
        if self.config.method == "centroid_unit":
            z = data.embeddings.astype(np.float64)
            y = data.labels.astype(bool)
            pos, neg = l2_normalize(z[y].mean(0)[None]), l2_normalize(z[~y].mean(0)[None])
            return AxisSet((name,), pos, neg)
        pos, neg = endpoints_for_rule(rule.w, rule.t, rule.h, rule.anchor)
        return AxisSet((name,), pos[None], neg[None])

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


# ---------------------------------------------------------------- text learner (the paper's)

@dataclass
class TextLearnerConfig:
    """Frozen-vision fine-tuning of the text tower on given image embeddings.

    Few steps on few labels is the point: small stratified updates forget least.
    ``temperature`` None takes T = 1/exp(logit_scale) from the model.
    """

    steps: int = 40
    lr: float = 1e-4
    weight_decay: float = 0.01
    temperature: float | None = 0.07
    replay_per_affordance: int = 8
    batch_size: int = 0        # 0: every example in every step (the sets are tiny)
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.steps < 1 or self.lr <= 0 or self.weight_decay < 0 or self.replay_per_affordance < 0:
            raise ConfigError("text.steps ≥ 1, text.lr > 0, text.weight_decay ≥ 0 and "
                              "text.replay_per_affordance ≥ 0")
        if self.temperature is not None and self.temperature <= 0:
            raise ConfigError(f"text.temperature must be positive, got {self.temperature}")
        if self.batch_size < 0 or self.threads < 1:
            raise ConfigError("text.batch_size ≥ 0 and text.threads ≥ 1")


@dataclass
class TextFit:
    """A trained copy of the model (only its text tower differs), its K axes and the log."""

    axes: AxisSet
    log: dict
    model: Any  # torch.nn.Module: adopt it (``backbone(bb)``) if the candidate is accepted

    def backbone(self, bb):
        return dataclasses.replace(bb, model=self.model)


class TextLearner:
    """Fine-tune ONLY the text tower (frozen-vision) with the A4D loss on image embeddings.

    No image goes through the encoder: the embeddings are the robots' (same encoder), so
    the encoder fingerprint cannot change — checked after training. The backbone passed in
    is not modified; :attr:`TextFit.model` is a trained copy.
    """

    kind = "text"

    def __init__(self, backbone, prompts: Sequence[AffordancePrompt], config: TextLearnerConfig | None = None,
                 replay: Examples | None = None):
        if not hasattr(backbone.model, "encode_text"):
            raise UserInputError("the text learner needs a model with a text tower; use learner = 'prototype'")
        names = [p.name for p in prompts]
        if len(set(names)) != len(names):
            raise UserInputError(f"duplicate affordance prompts: {names}")
        self.backbone = backbone
        self.prompts = list(prompts)
        self.config = config or TextLearnerConfig()
        self.replay_source = dict(replay or {})

    def replay_set(self, changed: str) -> dict[str, LabelledSet]:
        """A stratified sample of ``replay_per_affordance`` crops of every earlier affordance."""
        n = self.config.replay_per_affordance
        out = {}
        for p in self.prompts:
            src = self.replay_source.get(p.name)
            if p.name == changed or src is None or src.n == 0 or n == 0:
                continue
            out[p.name] = src.subset(stratified_sample(src.labels, src.object_ids, n, self.config.seed))
        return out

    def fit(self, name: str, data: LabelledSet) -> TextFit:
        import torch
        import torch.nn.functional as F

        from a4d_edge.backbone import Backbone, state_fingerprint
        from a4d_edge.train.loss import a4d_loss
        from a4d_edge.train.trainer import set_trainable

        cfg = self.config
        names = [p.name for p in self.prompts]
        if name not in names:
            raise UserInputError(f"no prompt for {name!r} among {names}")
        bb = self.backbone
        if data.dim != bb.embed_dim:
            raise UserInputError(f"embeddings are {data.dim}-D, the model's are {bb.embed_dim}-D")
        replay = self.replay_set(name)
        parts = [(name, data)] + list(replay.items())
        z = np.concatenate([d.embeddings for _, d in parts])
        aff = np.concatenate([np.full(d.n, names.index(a)) for a, d in parts])
        lab = np.concatenate([d.labels for _, d in parts])
        t0 = time.monotonic()
        prev_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        try:
            torch.manual_seed(cfg.seed)
            model = copy.deepcopy(bb.model)
            model.eval()  # no dropout: the same text features the axes are later computed with
            fp_before = state_fingerprint(model.visual.state_dict())
            params = set_trainable(model, "frozen_vision")
            skip = {id(p) for n_, p in model.named_parameters() if n_.startswith("logit_")}
            params = [p for p in params if id(p) not in skip]
            for p in model.parameters():
                if id(p) in skip:
                    p.requires_grad_(False)
            opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
            temp = cfg.temperature
            if temp is None:
                temp = float(1.0 / model.logit_scale.detach().exp())
            tok = bb.tokenizer([p.positive for p in self.prompts] + [p.negative for p in self.prompts])
            k = len(self.prompts)
            zt, at, lt = torch.from_numpy(z), torch.from_numpy(aff), torch.from_numpy(lab)
            rng = np.random.default_rng(cfg.seed)

            def axes_now():
                e = F.normalize(model.encode_text(tok), dim=-1)
                return e[:k], e[k:]

            with torch.no_grad():
                zp, zn = axes_now()
                loss0 = float(a4d_loss(zt, zp, zn, at, lt, temp))
            losses = []
            for _ in range(cfg.steps):
                if cfg.batch_size and cfg.batch_size < len(lab):
                    idx = torch.from_numpy(np.sort(rng.choice(len(lab), cfg.batch_size, replace=False)))
                    zb, ab, lb = zt[idx], at[idx], lt[idx]
                else:
                    zb, ab, lb = zt, at, lt
                zp, zn = axes_now()
                loss = a4d_loss(zb, zp, zn, ab, lb, temp)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
            with torch.no_grad():
                zp, zn = axes_now()
                loss_end = float(a4d_loss(zt, zp, zn, at, lt, temp))
            for p in model.parameters():
                p.requires_grad_(False)
            fp_after = state_fingerprint(model.visual.state_dict())
        finally:
            torch.set_num_threads(prev_threads)
        if fp_after != fp_before:  # cannot happen unless set_trainable changed: never ship such axes
            raise RuntimeError("the image encoder changed during frozen-vision training")
        before_axes = bb.axes(self.prompts)
        trained = Backbone(model, bb.tokenizer, bb.preprocess, bb.spec, bb.embed_dim)
        axes = trained.axes(self.prompts)
        acc = {a: {"before": axis_metrics(before_axes, a, d)["accuracy"], "after": axis_metrics(axes, a, d)["accuracy"]}
               for a, d in parts}
        tlog = {"learner": "text", "variant": "frozen_vision", "changed": name, "steps": cfg.steps, "lr": cfg.lr,
                "weight_decay": cfg.weight_decay, "temperature": temp, "seed": cfg.seed,
                "examples": {a: {"n": d.n, "n_pos": d.n_pos} for a, d in parts},
                "loss_start": loss0, "loss_end": loss_end, "loss": losses, "train_accuracy": acc,
                "encoder_fingerprint": fp_after, "seconds": round(time.monotonic() - t0, 3)}
        log.info("text learner on %s: %d examples (+%d replay), loss %.4f → %.4f in %d steps",
                 name, data.n, len(lab) - data.n, loss0, loss_end, cfg.steps)
        return TextFit(axes, tlog, model)

    def fit_axis(self, name: str, data: LabelledSet) -> AxisSet:
        return self.fit(name, data).axes.select([name])


# ---------------------------------------------------------------- calibration

@dataclass
class CalibrationFit:
    """Tables for every axis of ``names``, what was done for each, and the scores they were fitted on."""

    names: tuple[str, ...]
    tables: CalibrationTables
    notes: dict[str, str]
    n: dict[str, int] = field(default_factory=dict)
    ece: dict[str, float] = field(default_factory=dict)

    def provenance(self) -> dict:
        """For ``bundle.build(calibration=...)``."""
        return {"method": "isotonic", "fit": "held-out labelled crops of the discovery store",
                "notes": self.notes, "n": self.n, "ece_in_sample": self.ece}


def _row(tables: CalibrationTables, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One axis's knots with the padding (repeats of the last knot) removed."""
    x, y = tables.x[k], tables.y[k]
    m = len(x)
    while m > 2 and x[m - 1] == x[m - 2] and y[m - 1] == y[m - 2]:
        m -= 1
    return x[:m].copy(), y[:m].copy()


def _scores(axes: AxisSet, name: str, z: np.ndarray) -> np.ndarray:
    """float32 r = clip(λ, 0, 1) of one axis, from the reference."""
    return score(project(z, axes))[:, axes.names.index(name)]


def cross_fitted_scores(learner: AxisLearner, name: str, train: LabelledSet, held: LabelledSet,
                        axes: AxisSet | None = None, folds: int = 2,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray, str]:
    """Out-of-fold r for every labelled crop of ``name``, pooled; (r, y, note).

    ``folds == 2``: the folds are the training split A and the held-out split B. r on B
    comes from the candidate (``axes``, trained on A); r on A from a second learner trained
    on B only. ``folds > 2``: A ∪ B is cut into that many object-disjoint folds and each
    fold is scored by a learner trained on the others. Either way every r is out-of-sample
    for the learner that produced it; the pooled table is then applied to the candidate,
    whose scores come from a learner trained on a similar amount of data.
    """
    if folds == 2:
        if axes is None:
            axes = learner.fit_axis(name, train)
        r_b = _scores(axes, name, held.embeddings)
        if held.n_pos and held.n_neg:
            ax_b = learner.fit_axis(name, held)
            r_a = _scores(ax_b, name, train.embeddings)
            r = np.concatenate([r_a, r_b])
            y = np.concatenate([train.labels, held.labels])
            return r, y, f"cross-fitted on 2 folds (A={train.n} train, B={held.n} held-out), pooled {len(r)} scores"
        return r_b, held.labels, f"held-out only ({held.n}; fold B has one class, no reverse fit)"
    data = train.concat(held)
    fold = object_folds(data.labels, data.object_ids, folds, seed)
    rs, ys, used = [], [], 0
    for f in range(folds):
        tr, te = data.subset(np.flatnonzero(fold != f)), data.subset(np.flatnonzero(fold == f))
        if te.n == 0 or tr.n_pos == 0 or tr.n_neg == 0:
            continue
        rs.append(_scores(learner.fit_axis(name, tr), name, te.embeddings))
        ys.append(te.labels)
        used += 1
    if not rs:
        return np.zeros(0, F32), np.zeros(0, np.int64), f"no usable fold of {folds}"
    r, y = np.concatenate(rs), np.concatenate(ys)
    return r, y, f"cross-fitted on {used}/{folds} object folds, pooled {len(r)} out-of-fold scores"


def fit_calibration(axes: AxisSet, examples_by_affordance: Examples, min_samples: int = 8, folds: int = 2, *,
                    previous: CalibrationTables | None = None, previous_names: Sequence[str] | None = None,
                    learner: AxisLearner | None = None, train_examples: Examples | None = None,
                    seed: int = 0) -> CalibrationFit:
    """Isotonic tables per axis from labelled crops the axes were not trained on.

    - ``examples_by_affordance``: held-out crops per affordance; r = clip(λ, 0, 1) from
      ``a4d_edge.method`` in float32, fitted with ``a4d_edge.calibrate.fit_tables``.
    - Cross-fitting (few labels): for affordances in ``train_examples`` with a ``learner``
      and ``folds ≥ 2``, the table is fitted on pooled out-of-fold scores
      (:func:`cross_fitted_scores`) instead of the held-out crops alone.
    - An affordance with fewer than ``min_samples`` scores, or one class only, keeps its
      row of ``previous`` (aligned by ``previous_names``), or identity if it had none.
    """
    prev_names = list(previous_names) if previous_names is not None else (
        list(axes.names) if previous is not None and previous.k == axes.k else [])
    if previous is not None and len(prev_names) != previous.k:
        raise UserInputError(f"{previous.k} previous tables for {len(prev_names)} names")
    knots, notes, ns, eces = [], {}, {}, {}
    train_examples = train_examples or {}
    for name in axes.names:
        held = examples_by_affordance.get(name)
        r = y = None
        how = ""
        if learner is not None and folds >= 2 and name in train_examples and held is not None:
            r, y, how = cross_fitted_scores(learner, name, train_examples[name], held, axes, folds, seed)
        elif held is not None and held.n:
            r, y, how = _scores(axes, name, held.embeddings), held.labels, f"held-out ({held.n} crops)"
        if r is not None and y is not None and len(r) >= min_samples and len(np.unique(y)) == 2:
            t, tnotes = fit_tables(np.asarray(r, F32)[:, None], np.asarray(y, F32)[:, None],
                             np.ones((len(r), 1), bool), min_samples=min_samples)
            knots.append(_row(t, 0))
            notes[name] = f"{tnotes[0]}; {how}"
            ns[name] = int(len(r))
            eces[name] = expected_calibration_error(t.apply(np.asarray(r, F32)[:, None])[:, 0], y)
            continue
        why = ("no labelled crops" if r is None or y is None
               else f"{len(r)} scores, {len(np.unique(y))} class(es)")
        if name in prev_names and previous is not None:
            knots.append(_row(previous, prev_names.index(name)))
            notes[name] = f"previous table kept ({why}; needs {min_samples} with both classes)"
        else:
            knots.append((np.array([0.0, 1.0], F32), np.array([0.0, 1.0], F32)))
            notes[name] = f"identity ({why}; needs {min_samples} with both classes)"
    return CalibrationFit(tuple(axes.names), CalibrationTables.from_knots(knots), notes, ns, eces)


# ---------------------------------------------------------------- the gate

@dataclass
class GateConfig:
    """When a candidate bundle may replace the previous one.

    ``max_drop_points``: accuracy points (on ``metric``) an earlier affordance may lose;
    ``min_gain_points``: the changed affordance must beat the previous bundle by strictly
    more than this; ``must_beat_constant``: and beat the best constant guess (for a new
    affordance the previous bundle cannot answer, so that guess *is* "before").
    """

    min_labels: int = 16
    held_out_fraction: float = 0.4
    max_drop_points: float = 2.0
    min_gain_points: float = 0.0
    metric: str = "balanced_accuracy"
    min_held_out: int = 4
    # held-out crops of the changed affordance needed in each class: with one positive, the
    # balanced accuracy is that one crop's answer, a coin a candidate can win by luck
    min_held_out_per_class: int = 2
    must_beat_constant: bool = True

    def __post_init__(self) -> None:
        if self.metric not in GATE_METRICS:
            raise ConfigError(f"gate.metric {self.metric!r}; expected one of {GATE_METRICS}")
        if not 0.0 < self.held_out_fraction < 1.0:
            raise ConfigError(f"gate.held_out_fraction must lie in (0, 1), got {self.held_out_fraction}")
        if self.min_labels < 2 or self.min_held_out < 1 or self.max_drop_points < 0 or self.min_held_out_per_class < 1:
            raise ConfigError("gate.min_labels ≥ 2, gate.min_held_out ≥ 1, gate.min_held_out_per_class ≥ 1, "
                              "gate.max_drop_points ≥ 0")


@dataclass
class GateResult:
    changed: str
    metric: str
    accepted: bool
    reasons: list[str]                  # why it was rejected (empty when accepted)
    checks: list[dict]                  # every check made, passed or not
    per_affordance: dict[str, dict]     # figures per affordance
    config: dict

    def figures(self) -> dict:
        """JSON-able summary (goes into the bundle manifest and the peer's status)."""
        return {"changed": self.changed, "metric": self.metric, "accepted": self.accepted,
                "reasons": list(self.reasons), "checks": list(self.checks),
                "per_affordance": self.per_affordance, "config": self.config}


def _pts(x: float | None) -> float | None:
    return None if x is None else round(100.0 * x, 3)


class Gate:
    """Compare a candidate with the previous bundle on held-out crops (decisions λ > ½)."""

    def __init__(self, config: GateConfig | None = None):
        self.config = config or GateConfig()

    def evaluate(self, candidate_axes: AxisSet, candidate_tables: CalibrationTables,
                 previous_axes: AxisSet | None, previous_tables: CalibrationTables | None,
                 held_out: Examples, changed: str, *, zero_shot_axes: AxisSet | None = None,
                 n_labels: int | None = None) -> GateResult:
        cfg = self.config
        m = cfg.metric
        if candidate_tables.k != candidate_axes.k:
            raise UserInputError(f"{candidate_tables.k} tables for {candidate_axes.k} candidate axes")
        reasons: list[str] = []
        checks: list[dict] = []

        def check(aff: str, kind: str, passed: bool, text: str, **kw) -> None:
            checks.append({"affordance": aff, "check": kind, "passed": bool(passed), "detail": text, **kw})
            if not passed:
                reasons.append(f"{aff}: {text}")

        per: dict[str, dict] = {}
        if changed not in candidate_axes.names:
            check(changed, "present", False, "the candidate has no axis for the changed affordance")
        if previous_axes is not None:
            for a in previous_axes.names:
                if a not in candidate_axes.names:
                    check(a, "present", False, "the candidate drops this axis")
        if n_labels is not None:
            check(changed, "min_labels", n_labels >= cfg.min_labels,
                  f"{n_labels} labels (gate needs {cfg.min_labels})", value=n_labels, limit=cfg.min_labels)
        for a in candidate_axes.names:
            data = held_out.get(a)
            if data is None or data.n == 0:
                if a == changed:
                    check(a, "held_out", False, "no held-out crops to measure on")
                continue
            after = axis_metrics(candidate_axes, a, data)
            const = constant_guess(data.labels)
            fig: dict[str, Any] = {"n": data.n, "n_pos": data.n_pos, "after": after,
                                   "constant": const}
            if previous_axes is not None and a in previous_axes.names:
                before, source = axis_metrics(previous_axes, a, data), "previous bundle"
            else:
                before = dict(const)
                source = (f"best constant guess (always {const['value']}): the previous bundle has no axis "
                          f"for {a}")
            fig["before"], fig["before_source"] = before, source
            if zero_shot_axes is not None and a in zero_shot_axes.names:
                fig["zero_shot"] = axis_metrics(zero_shot_axes, a, data)
            k = candidate_axes.names.index(a)
            prob = candidate_tables.apply(score(project(data.embeddings, candidate_axes)))[:, k]
            fig["ece_after"] = expected_calibration_error(prob, data.labels)
            fig["delta_points"] = (None if before[m] is None or after[m] is None
                                   else round(100.0 * (after[m] - before[m]), 3))
            per[a] = fig
            if a == changed:
                check(a, "min_held_out", data.n >= cfg.min_held_out,
                      f"{data.n} held-out crops (needs {cfg.min_held_out})", value=data.n, limit=cfg.min_held_out)
                if m == "balanced_accuracy" and (data.n_pos == 0 or data.n_pos == data.n):
                    check(a, "both_classes", False, "held-out crops have one class only: balanced accuracy "
                                                    "cannot be measured")
                else:
                    fewest = min(data.n_pos, data.n - data.n_pos)
                    check(a, "per_class", fewest >= cfg.min_held_out_per_class,
                          f"{data.n_pos} positive and {data.n - data.n_pos} negative held-out crops (needs "
                          f"{cfg.min_held_out_per_class} of each)", value=fewest, limit=cfg.min_held_out_per_class)
                gain = fig["delta_points"]
                check(a, "gain", gain is not None and gain > cfg.min_gain_points,
                      f"{m} {_fmt(before[m])} → {_fmt(after[m])} ({_signed(gain)} points vs {source.split(':')[0]}; "
                      f"needs > {_signed(cfg.min_gain_points)})", value=gain, limit=cfg.min_gain_points)
                if cfg.must_beat_constant and source == "previous bundle":
                    g2 = None if after[m] is None else 100.0 * (after[m] - const[m])
                    check(a, "beats_constant", g2 is not None and g2 > cfg.min_gain_points,
                          f"{m} {_fmt(after[m])} vs constant guess {_fmt(const[m])}", value=_round(g2),
                          limit=cfg.min_gain_points)
            elif previous_axes is not None and a in previous_axes.names:
                drop = None if fig["delta_points"] is None else -fig["delta_points"]
                check(a, "forgetting", drop is not None and drop <= cfg.max_drop_points,
                      f"{m} {_fmt(before[m])} → {_fmt(after[m])} (drop {_signed(drop)} points; "
                      f"limit {cfg.max_drop_points})", value=drop, limit=cfg.max_drop_points)
        accepted = not reasons
        return GateResult(changed, m, accepted, reasons, checks, per, dataclasses.asdict(cfg))


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _signed(x: float | None) -> str:
    return "n/a" if x is None else f"{x:+.1f}"


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 3)


# ---------------------------------------------------------------- orchestration

@dataclass
class LearnConfig:
    """``[learn]`` of the discovery peer: which learner, how many labels, calibration, gate."""

    learner: str = "prototype"          # "text" (the paper's; needs a text tower) or "prototype" (any encoder)
    min_labels: int = 16                # labels of the new affordance before learning is tried (saturates near 16)
    calibration_folds: int = 2          # ≥ 2: cross-fitted isotonic tables; 0/1: held-out split only
    calibration_min_samples: int = 8    # fewer scores (or one class): the axis keeps its previous table
    recalibrate_unchanged: bool = False  # prototype learner: also refit the tables of axes it did not change
    seed: int = 0
    prototype: PrototypeConfig = field(default_factory=PrototypeConfig)
    text: TextLearnerConfig = field(default_factory=TextLearnerConfig)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ConfigError(f"learn.learner {self.learner!r}; expected one of {LEARNERS}")
        if self.min_labels < 2 or self.calibration_folds < 0 or self.calibration_min_samples < 2:
            raise ConfigError("learn.min_labels ≥ 2, calibration_folds ≥ 0, calibration_min_samples ≥ 2")


@dataclass
class Candidate:
    """A learned update, gated; the peer builds and signs a bundle from it when ``accepted``."""

    name: str
    learner: str
    accepted: bool
    reasons: list[str]
    axes: AxisSet | None = None
    tables: CalibrationTables | None = None
    prompts: list[AffordancePrompt] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    model: Any = None   # text learner: the model with the updated text tower (adopt it on acceptance)
    log: dict = field(default_factory=dict)  # the learner's full training log (per-step losses)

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


def learn_affordance(name: str, examples: Examples, *, config: LearnConfig | None = None,
                     previous_axes: AxisSet | None = None, previous_tables: CalibrationTables | None = None,
                     previous_prompts: Sequence[AffordancePrompt] | None = None,
                     prompt: AffordancePrompt | None = None, backbone=None,
                     zero_shot_axes: AxisSet | None = None, fixed_axes: Collection[str] = ()) -> Candidate:
    """Labelled crops → split → learner → calibration → gate → :class:`Candidate`.

    ``examples``: every affordance's labelled crops (the store's, as arrays). The new
    affordance's are split by object into training and held-out parts
    (``gate.held_out_fraction``); the earlier affordances' too — their training parts feed
    the text learner's replay, their held-out parts the gate's forgetting check.
    ``fixed_axes`` (text learner): axes whose endpoints are carried over unchanged, e.g.
    prototype axes in a lineage that is otherwise text-derived.
    """
    cfg = config or LearnConfig()
    if name not in examples:
        raise UserInputError(f"no labelled crops for {name!r}")
    data = examples[name]
    prompts = _prompts(previous_axes, previous_prompts, name, prompt)
    if previous_tables is not None and previous_axes is not None and previous_tables.k != previous_axes.k:
        raise UserInputError(f"{previous_tables.k} previous tables for {previous_axes.k} previous axes")
    if previous_axes is not None and data.n and data.dim != previous_axes.dim:
        raise UserInputError(f"embeddings are {data.dim}-D, the previous bundle's axes {previous_axes.dim}-D")
    short = []
    if data.n < cfg.min_labels:
        short.append(f"{data.n} labels, learning needs {cfg.min_labels}")
    if data.n_pos < 2 or data.n_neg < 2:
        short.append(f"{data.n_pos} positive and {data.n_neg} negative labels: need at least 2 of each")
    if short:
        return Candidate(name, cfg.learner, False, short, prompts=prompts,
                         figures={"labels": {"n": data.n, "n_pos": data.n_pos}})
    held_frac = cfg.gate.held_out_fraction
    train: dict[str, LabelledSet] = {}
    held: dict[str, LabelledSet] = {}
    for a, ex in examples.items():
        if ex.n < 2:
            continue
        tr, ho = stratified_split(ex.labels, ex.object_ids, held_frac, cfg.seed)
        train[a], held[a] = ex.subset(tr), ex.subset(ho)
    model = None
    tlog: dict = {}
    learner: AxisLearner
    if cfg.learner == "prototype":
        learner = PrototypeLearner(cfg.prototype, zero_shot=zero_shot_axes)
        axes = replace_axis(previous_axes, learner.fit_axis(name, train[name]))
        rule = learner.fit_rule(train[name], name)
        tlog = {"learner": "prototype", "method": cfg.prototype.method, "threshold": cfg.prototype.threshold,
                "rule": {"t": rule.t, "h": rule.h, "w_norm": float(np.linalg.norm(rule.w))},
                "examples": {name: {"n": train[name].n, "n_pos": train[name].n_pos}}}
        recal = {name} | (set(axes.names) if cfg.recalibrate_unchanged else set())
    else:
        if backbone is None:
            raise UserInputError("learner 'text' needs the backbone with its text tower")
        replay = {a: s for a, s in train.items() if a != name}
        learner = TextLearner(backbone, prompts, cfg.text, replay=replay)
        fit = learner.fit(name, train[name])
        axes, tlog, model = fit.axes, fit.log, fit.model
        for a in fixed_axes:
            if previous_axes is not None and a in previous_axes.names and a != name:
                axes = replace_axis(axes, previous_axes.select([a]))
        recal = set(axes.names) - set(fixed_axes)  # every text axis moved: refit all that have held-out crops
    cal = fit_calibration(axes, {a: held[a] for a in recal if a in held}, cfg.calibration_min_samples,
                          cfg.calibration_folds, previous=previous_tables,
                          previous_names=None if previous_axes is None else previous_axes.names,
                          learner=learner, train_examples={name: train[name]}, seed=cfg.seed)
    gate = Gate(cfg.gate).evaluate(axes, cal.tables, previous_axes, previous_tables, held, name,
                                   zero_shot_axes=zero_shot_axes, n_labels=data.n)
    figures = {"learner": learner.kind, "labels": {"n": data.n, "n_pos": data.n_pos},
               "split": {a: {"train": train[a].n, "held_out": held[a].n} for a in train},
               "gate": gate.figures(), "calibration": cal.notes, "training": _summary(tlog)}
    log.info("candidate for %s (%s learner): %s%s", name, learner.kind, "accepted" if gate.accepted else "rejected",
             "" if gate.accepted else " — " + "; ".join(gate.reasons))
    return Candidate(name, learner.kind, gate.accepted, gate.reasons, axes, cal.tables, prompts, figures,
                     cal.provenance(), model, tlog)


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
