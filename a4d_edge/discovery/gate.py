"""The gate: may a learned axis replace what the robots run? Decided on evidence with a bound.

Why it looks like this (measured from outside on objects the peer never labelled,
``a4d-edge eval loops``): a gate that scores a handful of held-out crops and accepts the first candidate
that beats the constant guess pushes axes at chance — with enough retries, luck passes.
So this gate

- scores every labelled object out of sample (k-fold cross-fitting by object,
  :func:`cross_fitted_evidence`), not a split of a few crops;
- scores what robots act on: the calibrated η, its ``present``/``absent``/``uncertain``
  state at τ (``a4d_edge.method.state``), the fraction decided (coverage), and the
  balanced accuracy of η > ½;
- accepts only when a lower confidence bound on that balanced accuracy, by object, clears
  the best constant guess (0.5) by ``margin`` — the bound is the MOVER combination of one
  Wilson bound per class (:func:`balanced_lower_bound`), at a level that halves with every
  look at the same affordance (:func:`alpha_for_look`: the looks together spend at most
  ``alpha``), so retrying cannot turn luck into acceptance;
- says ``insufficient_evidence`` (with the counts) when even a perfect candidate could not
  clear the bound on the objects at hand — that verdict spends no look;
- compares a refit with the axis the robots already run on the same objects, paired
  (:func:`paired_lower_bound`, a stratified bootstrap by object): accepted only when the
  improvement's lower bound is above 0; the forgetting check on axes that moved uses the
  same paired bound;
- refuses a calibration table that can never leave the uncertain band (``never_decides``)
  before it measures anything.

Every λ, η and state here comes from ``a4d_edge.method``. See ``docs/discovery.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from a4d_edge.errors import ConfigError
from a4d_edge.learning.data import object_folds
from a4d_edge.method import CalibrationTables, state
from a4d_edge.metrics import balanced_by_object

F32 = np.float32

# Verdicts: what the peer does next depends on which one it gets.
ACCEPTED = "accepted"                 # sign and push
REJECTED = "rejected"                 # a look was spent; retry only on grown evidence
INSUFFICIENT = "insufficient_evidence"  # no look spent; ask for more labels of this affordance
VERDICTS = (ACCEPTED, REJECTED, INSUFFICIENT)


@dataclass
class GateConfig:
    """When a candidate may replace what the robots run (``[learn.gate]``).

    - ``alpha``: the error the looks at one affordance may spend together (look j is tested
      at ``alpha · 2^-j``);
    - ``margin``: the lower bound of balanced accuracy must reach 0.5 (any constant guess)
      plus this; ``min_balanced_accuracy``: the point figure must reach this too;
    - ``min_coverage``: the fraction of held-out crops the candidate decides (η ≤ τ or
      η ≥ 1 − τ) — below it the candidate is refused as ``never_decides``;
    - ``folds``: object folds of the cross-fitted evidence (fewer when a class has fewer
      objects); ``min_objects_per_class``: below it the verdict is ``insufficient_evidence``;
    - ``evidence_growth``: after a rejection the next look waits until the labelled objects
      grew by this fraction;
    - ``max_drop_points``: an axis the update moved may lose at most this many balanced
      accuracy points, by the paired lower bound; ``bootstrap``: resamples of that bound;
    - ``held_out_fraction``: the text learner's split of the other affordances' crops into
      replay and the forgetting check.
    """

    min_labels: int = 16
    alpha: float = 0.05
    margin: float = 0.10
    min_balanced_accuracy: float = 0.75
    min_coverage: float = 0.2
    folds: int = 5
    min_objects_per_class: int = 4
    evidence_growth: float = 0.5
    max_drop_points: float = 2.0
    bootstrap: int = 2000
    held_out_fraction: float = 0.4
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 0.5:
            raise ConfigError(f"learn.gate.alpha must lie in (0, 0.5), got {self.alpha}")
        if not 0.0 <= self.margin < 0.5:
            raise ConfigError(f"learn.gate.margin must lie in [0, 0.5), got {self.margin}")
        if not 0.5 <= self.min_balanced_accuracy <= 1.0:
            raise ConfigError("learn.gate.min_balanced_accuracy must lie in [0.5, 1], "
                              f"got {self.min_balanced_accuracy}")
        if not 0.0 <= self.min_coverage <= 1.0:
            raise ConfigError(f"learn.gate.min_coverage must lie in [0, 1], got {self.min_coverage}")
        if not 0.0 < self.held_out_fraction < 1.0:
            raise ConfigError(f"learn.gate.held_out_fraction must lie in (0, 1), got {self.held_out_fraction}")
        if self.min_labels < 2 or self.folds < 2 or self.min_objects_per_class < 2:
            raise ConfigError("learn.gate.min_labels ≥ 2, learn.gate.folds ≥ 2, learn.gate.min_objects_per_class ≥ 2")
        if self.evidence_growth < 0 or self.max_drop_points < 0 or self.bootstrap < 100:
            raise ConfigError("learn.gate.evidence_growth ≥ 0, learn.gate.max_drop_points ≥ 0, "
                              "learn.gate.bootstrap ≥ 100")


# ---------------------------------------------------------------- bounds

def alpha_for_look(alpha: float, look: int) -> float:
    """The level of look ``look`` (1, 2, …): α/2, α/4, … — all looks together spend at most α."""
    if look < 1:
        raise ValueError(f"looks count from 1, got {look}")
    return alpha * 0.5 ** look


def z_value(alpha: float) -> float:
    return NormalDist().inv_cdf(1.0 - alpha)


def wilson_bounds(p_hat: float, n: float, z: float) -> tuple[float, float]:
    """Wilson score interval of a proportion ``p_hat`` observed on ``n`` units (one-sided z)."""
    if n <= 0:
        return 0.0, 1.0
    z2 = z * z
    centre = (p_hat + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(max(p_hat * (1 - p_hat) / n + z2 / (4 * n * n), 0.0)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def balanced_lower_bound(p1: float, n1: float, p0: float, n0: float, z: float) -> float:
    """Lower bound of (p1 + p0) / 2 from one Wilson bound per class (MOVER, Zou & Donner 2008).

    Closer to the nominal level than adding the two one-sided bounds (that is a Bonferroni
    bound, much too strict at a dozen objects a class), and unlike the normal
    approximation it does not collapse to the point figure when every object is right.
    """
    l1, _ = wilson_bounds(p1, n1, z)
    l0, _ = wilson_bounds(p0, n0, z)
    return (p1 + p0) / 2 - math.sqrt((p1 - l1) ** 2 + (p0 - l0) ** 2) / 2


def balanced_with_bound(correct: np.ndarray, labels: np.ndarray, object_ids: Sequence[str], alpha: float) -> dict:
    """Balanced accuracy by object with its lower bound at level ``alpha``."""
    r = balanced_by_object(correct, labels, object_ids)
    if r["balanced_accuracy"] is None:
        return {**r, "lower": None, "alpha": alpha}
    lower = balanced_lower_bound(r["pos_recall"], r["pos_objects"], r["neg_recall"], r["neg_objects"],
                                 z_value(alpha))
    return {**r, "lower": lower, "alpha": alpha}


def best_possible_lower_bound(n_pos_objects: int, n_neg_objects: int, alpha: float) -> float:
    """The bound a candidate right on every object would get: the most these objects can show."""
    if not n_pos_objects or not n_neg_objects:
        return 0.0
    return balanced_lower_bound(1.0, n_pos_objects, 1.0, n_neg_objects, z_value(alpha))


def paired_lower_bound(correct_new: np.ndarray, correct_old: np.ndarray, labels: np.ndarray,
                       object_ids: Sequence[str], alpha: float, resamples: int = 2000, seed: int = 0) -> dict:
    """Lower bound of balanced accuracy(new) − balanced accuracy(old) on the same crops.

    Paired by object: each object contributes its difference in the fraction of right
    crops; objects are resampled with replacement within their class (a stratified
    bootstrap, seeded), and the bound is the ``alpha`` quantile of the resampled differences.
    """
    new = np.asarray(correct_new, np.float64).ravel()
    old = np.asarray(correct_old, np.float64).ravel()
    labels = np.asarray(labels).astype(int).ravel()
    diffs: dict[int, list[float]] = {0: [], 1: []}
    for c in (0, 1):
        per: dict[str, list[float]] = {}
        for d, y, o in zip(new - old, labels, object_ids, strict=True):
            if y == c:
                per.setdefault(str(o), []).append(float(d))
        diffs[c] = [float(np.mean(v)) for v in per.values()]
    if not diffs[0] or not diffs[1]:
        return {"delta": None, "lower": None, "alpha": alpha, "objects": [len(diffs[0]), len(diffs[1])]}
    d1, d0 = np.asarray(diffs[1]), np.asarray(diffs[0])
    delta = float((d1.mean() + d0.mean()) / 2)
    if not d1.any() and not d0.any():  # the same decision on every crop: no difference to bound
        return {"delta": 0.0, "lower": 0.0, "upper": 0.0, "alpha": alpha, "objects": [len(d0), len(d1)]}
    rng = np.random.default_rng(seed)
    b1 = d1[rng.integers(0, len(d1), size=(resamples, len(d1)))].mean(1)
    b0 = d0[rng.integers(0, len(d0), size=(resamples, len(d0)))].mean(1)
    boot = (b1 + b0) / 2
    return {"delta": delta, "lower": float(np.quantile(boot, alpha)), "upper": float(np.quantile(boot, 1 - alpha)),
            "alpha": alpha, "objects": [len(d0), len(d1)]}


# ---------------------------------------------------------------- what robots act on

def table_decides(y: np.ndarray, tau: float) -> tuple[bool, str]:
    """Whether a calibration row with levels ``y`` can say both present and absent at τ."""
    levels = np.unique(np.asarray(y, F32))
    if len(levels) < 2:
        return False, f"the table is flat at η = {float(levels[0]):.3f}: every crop would be the same"
    hi, lo = levels.max(), levels.min()
    t = F32(tau)  # the graph's float32 comparisons (a4d_edge.method.state)
    missing = [what for what, ok in ((f"present (η ≥ {1 - tau:.2f})", hi >= F32(1.0) - t),
                                     (f"absent (η ≤ {tau:.2f})", lo <= t)) if not ok]
    if missing:
        return False, (f"the table's η spans [{float(lo):.3f}, {float(hi):.3f}]: it can never say "
                       f"{' or '.join(missing)} at τ = {tau:g}")
    return True, f"η spans [{float(lo):.3f}, {float(hi):.3f}] in {len(levels)} levels"


def acting_metrics(eta: np.ndarray, labels: np.ndarray, object_ids: Sequence[str], tau: float,
                   alpha: float) -> dict:
    """What a planner would get from these η: coverage, accuracy of decided crops, η > ½ by object."""
    eta = np.asarray(eta, F32).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    st = state(eta, tau)
    decided = st != "uncertain"
    coverage = float(decided.mean()) if len(st) else 0.0
    said_present = st == "present"
    dec_acc = float((said_present[decided] == y[decided]).mean()) if decided.any() else None
    correct = (eta > F32(0.5)) == y
    ba = balanced_with_bound(correct, y, object_ids, alpha)
    return {"n": int(len(y)), "n_pos": int(y.sum()), "coverage": coverage, "decided": int(decided.sum()),
            "decided_accuracy": dec_acc, "present": int(said_present.sum()), "absent": int((st == "absent").sum()),
            **{k: ba[k] for k in ("balanced_accuracy", "lower", "alpha", "pos_objects", "neg_objects",
                                  "pos_recall", "neg_recall")}}


# ---------------------------------------------------------------- cross-fitted evidence

@dataclass
class Evidence:
    """Out-of-sample λ and η of one affordance for every labelled crop, and how they were made."""

    lam: np.ndarray           # [N] float32, each from a learner that never saw the crop's object
    eta: np.ndarray           # [N] float32, each through a table fitted without the crop's fold
    labels: np.ndarray        # [N] int
    object_ids: list[str]
    index: np.ndarray         # [N] the crops' positions in the data the evidence was made from
    folds: int
    note: str


def object_counts(labels: np.ndarray, object_ids: Sequence[str]) -> tuple[int, int]:
    """(objects with a positive crop, objects with a negative crop)."""
    pos = {str(o) for y, o in zip(labels, object_ids, strict=True) if int(y) == 1}
    neg = {str(o) for y, o in zip(labels, object_ids, strict=True) if int(y) == 0}
    return len(pos), len(neg)


def cross_fitted_evidence(fit_lambda: Callable[[np.ndarray, np.ndarray], Callable[[np.ndarray], np.ndarray]],
                          fit_table: Callable[[np.ndarray, np.ndarray], CalibrationTables],
                          embeddings: np.ndarray, labels: np.ndarray, object_ids: Sequence[str],
                          folds: int, seed: int) -> Evidence:
    """k-fold by object: λ of each fold from a learner fitted on the others; η from a table
    fitted on the other folds' out-of-fold λ.

    ``fit_lambda(train_idx, …)`` returns a function z → λ; ``fit_table(λ, y)`` a one-row table.
    """
    labels = np.asarray(labels).astype(np.int64).ravel()
    n_pos, n_neg = object_counts(labels, object_ids)
    k = max(2, min(folds, n_pos, n_neg))
    fold = object_folds(labels, object_ids, k, seed)
    lam = np.zeros(len(labels), F32)
    used = np.zeros(len(labels), bool)
    for f in range(k):
        te, tr = fold == f, fold != f
        if not te.any() or len(np.unique(labels[tr])) < 2:
            continue
        lam[te] = fit_lambda(np.flatnonzero(tr), labels[tr])(embeddings[te])
        used[te] = True
    eta = np.full(len(labels), F32(0.5))
    for f in range(k):
        te, tr = (fold == f) & used, (fold != f) & used
        if te.any() and len(np.unique(labels[tr])) == 2:
            eta[te] = fit_table(lam[tr], labels[tr]).apply(lam[te][:, None])[:, 0]
    keep = np.flatnonzero(used)
    return Evidence(lam[keep], eta[keep], labels[keep], [str(object_ids[int(i)]) for i in keep], keep, k,
                    f"{k}-fold cross-fitting by object over {len(set(object_ids))} objects "
                    f"({n_pos} with a positive crop, {n_neg} with a negative one), {len(keep)} crops")


# ---------------------------------------------------------------- the verdict

@dataclass
class GateResult:
    changed: str
    verdict: str                        # accepted | rejected | insufficient_evidence
    reasons: list[str]                  # "<code>: <detail>" for each failed check
    checks: list[dict]                  # every check made, passed or not
    per_affordance: dict[str, dict]     # figures per affordance
    look: int                           # which look at this affordance this was (0: none spent)
    config: dict

    @property
    def accepted(self) -> bool:
        return self.verdict == ACCEPTED

    def figures(self) -> dict:
        """JSON-able summary (goes into the bundle manifest, the store and the peer's status)."""
        return {"changed": self.changed, "verdict": self.verdict, "accepted": self.accepted,
                "reasons": list(self.reasons), "checks": list(self.checks), "look": self.look,
                "per_affordance": self.per_affordance, "config": self.config}

    def evidence_line(self) -> str:
        """One line a person reads: the verdict, n, positives, the figure and its bound."""
        f = self.per_affordance.get(self.changed, {})
        ev = f.get("evidence", {})
        parts = [f"{self.changed}: {self.verdict}"]
        if ev:
            parts.append(f"{ev.get('crops', '?')} crops of {ev.get('pos_objects', '?')}+{ev.get('neg_objects', '?')} "
                         f"objects (positive+negative)")
        act = f.get("acting")
        if act and act.get("balanced_accuracy") is not None:
            parts.append(f"balanced accuracy {act['balanced_accuracy']:.3f}, lower bound {act['lower']:.3f} "
                         f"at α={act['alpha']:.4g} (needs ≥ {f.get('bound_needed', 0):.3f}), "
                         f"coverage {act['coverage']:.2f}")
        paired = f.get("paired")
        if paired and paired.get("delta") is not None:
            parts.append(f"vs running axis {paired['delta']:+.3f} (lower bound {paired['lower']:+.3f})")
        if self.reasons:
            parts.append("; ".join(self.reasons))
        return " — ".join(parts)


class GateRecorder:
    """Collects checks and reasons for one :class:`GateResult`."""

    def __init__(self, changed: str, config: GateConfig, look: int):
        self.changed, self.config, self.look = changed, config, look
        self.reasons: list[str] = []
        self.checks: list[dict] = []
        self.per: dict[str, dict] = {}

    def check(self, affordance: str, code: str, passed: bool, detail: str, **figures: Any) -> bool:
        self.checks.append({"affordance": affordance, "check": code, "passed": bool(passed), "detail": detail,
                            **figures})
        if not passed:
            self.reasons.append(f"{code}: {affordance}: {detail}")
        return bool(passed)

    def result(self, verdict: str | None = None) -> GateResult:
        v = verdict or (ACCEPTED if not self.reasons else REJECTED)
        return GateResult(self.changed, v, self.reasons, self.checks, self.per,
                          self.look if v != INSUFFICIENT else 0, dataclasses.asdict(self.config))
