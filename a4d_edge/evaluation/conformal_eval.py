"""Section 7: conformal calibration (beyond the paper, which names it as future work).

Label-conditional split-conformal sets per affordance are fitted on ``calib`` scores, the
unclipped λ (``a4d_edge/conformal.py``; no ties at a clip, so the sets are not conservative);
a prediction is uncertain when its set holds both labels. Measured on the test splits: the
empirical coverage against the promised 1 − α, with the 95 % interval split conformal allows
for these sample sizes (the calibration draw makes each class's coverage Beta-distributed,
the test draw binomial on top: a beta-binomial per affordance and class, pooled by
simulation), the plain binomial interval, the fraction deferred, and isotonic deferral at
the same fraction. Setting A (seen classes) is
exchangeable with ``calib``; setting C (unseen classes) is not, so its coverage is not
guaranteed and is shown to see what happens. The same sets folded into the graph's
tables are checked to give the same uncertain flags on every test row.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import conformal as cf
from ..method import calibrate
from ..method import uncertain as iso_uncertain
from .context import Context
from .metrics import Predictions, binomial_interval, clopper_pearson, confidence
from .models import CALIBRATION_FIT
from .uncertainty import model_under_test

SPLITS = {"A": ("test_A",), "C": ("test_C",)}


def _matrix(p: Predictions, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows as one [N, K] matrix per record (one labelled axis per row): λ, y, mask."""
    k = np.array([names.index(a) for a in p.affordance], np.int64)
    n = len(p)
    r = np.zeros((n, len(names)), np.float32)
    y = np.zeros((n, len(names)), np.int64)
    mask = np.zeros((n, len(names)), bool)
    r[np.arange(n), k] = p.lam
    y[np.arange(n), k] = p.y
    mask[np.arange(n), k] = True
    return r, y, mask


def predicted_interval(th: cf.ConformalThresholds, p: Predictions, names: list[str], draws: int = 20000,
                       seed: int = 0) -> tuple[float, float]:
    """95 % interval of the pooled empirical coverage under exchangeability (beta-binomial per axis and class)."""
    rng = np.random.default_rng(seed)
    total = np.zeros(draws)
    n_test = 0
    for k, a in enumerate(names):
        for c, n_cal in ((1, th.n_pos[k]), (0, th.n_neg[k])):
            t = int(np.sum((p.affordance == a) & (p.y == c)))
            if t == 0:
                continue
            n_test += t
            q = cf.order_statistic_index(n_cal, th.alpha)
            if q > n_cal:
                total += t
                continue
            total += rng.binomial(t, rng.beta(q, n_cal + 1 - q, size=draws))
    frac = total / max(1, n_test)
    return float(np.percentile(frac, 2.5)), float(np.percentile(frac, 97.5))


def _coverage(th: cf.ConformalThresholds, p: Predictions, names: list[str]) -> float:
    r, y, _ = _matrix(p, names)
    k = np.array([names.index(a) for a in p.affordance], np.int64)
    return float(np.mean(cf.covered(r, y, th)[np.arange(len(p)), k]))


def resplit_interval(cal: Predictions, test: Predictions, names: list[str], alpha: float, draws: int = 400,
                     seed: int = 0) -> tuple[float, float]:
    """95 % range of the pooled coverage when ``cal``'s and ``test``'s objects are re-split at random.

    A world object gives several crops (views), whose scores move together; the beta-binomial
    interval treats every crop as an independent draw. Re-splitting by object — as many objects
    to calibration as ``cal`` has, the rest to test — draws from the split-conformal coverage
    under exchangeability of *objects*, which is what the data has (A's objects and ``calib``'s
    come from the same seen classes). The observed split is one such draw.
    """
    rng = np.random.default_rng(seed)
    pool = Predictions(*(np.concatenate([getattr(cal, f), getattr(test, f)]) for f in
                         ("split", "affordance", "object_id", "object_class", "image", "y", "lam")))
    objects = np.unique(pool.object_id.astype(str))
    n_cal = len(np.unique(cal.object_id.astype(str)))
    oid = pool.object_id.astype(str)
    cover = np.zeros(draws)
    for i in range(draws):
        in_cal = np.isin(oid, rng.permutation(objects)[:n_cal])
        c = pool.select(in_cal)
        r, y, mk = _matrix(c, names)
        cover[i] = _coverage(cf.fit_thresholds(r, y, mk, names, alpha), pool.select(~in_cal), names)
    return float(np.percentile(cover, 2.5)), float(np.percentile(cover, 97.5))


def evaluate_level(th: cf.ConformalThresholds, p: Predictions, names: list[str], tau: float) -> dict[str, Any]:
    r, y, mask = _matrix(p, names)
    k = np.array([names.index(a) for a in p.affordance], np.int64)
    rows = np.arange(len(p))
    cov = cf.covered(r, y, th)[rows, k]
    unc = cf.uncertain(r, th)[rows, k]
    has1, has0 = cf.prediction_sets(r, th)
    empty = (~has1 & ~has0)[rows, k]
    n = len(p)
    correct = p.correct
    kept_acc = float(np.mean(correct[~unc])) if (~unc).any() else None
    # isotonic at the same deferral: the same number of least confident by |η − ½|
    n_def = int(unc.sum())
    order = np.argsort(confidence(p, "eta"), kind="stable")
    iso_kept = np.ones(n, bool)
    iso_kept[order[:n_def]] = False
    iso_acc = float(np.mean(correct[iso_kept])) if iso_kept.any() else None
    per_class = {}
    for c in (0, 1):
        m = p.y == c
        per_class[str(c)] = {"n": int(m.sum()), "coverage": float(np.mean(cov[m])) if m.any() else None}
    emp = float(np.mean(cov))
    pi = predicted_interval(th, p, names)
    return {"alpha": th.alpha, "target": 1 - th.alpha, "n": n, "coverage": emp, "per_class": per_class,
            "clopper_pearson": clopper_pearson(int(cov.sum()), n), "binomial": binomial_interval(1 - th.alpha, n),
            "predicted_interval": pi, "within": bool(pi[0] <= emp <= pi[1]), "at_least_target": emp >= 1 - th.alpha,
            "deferred": float(np.mean(unc)), "empty": float(np.mean(empty)), "accuracy_kept": kept_acc,
            "accuracy_with_oracle": float((correct[~unc].sum() + unc.sum()) / n) if n else None,
            "isotonic_matched": {"deferred": n_def / n if n else None, "accuracy_kept": iso_acc,
                                 "accuracy_with_oracle": float((correct[iso_kept].sum() + (~iso_kept).sum()) / n)
                                 if n else None},
            "isotonic_tau": {"deferred": float(np.mean(iso_uncertain(p.eta, tau))) if p.eta is not None else None}}


def compute(ctx: Context) -> dict:
    pred, source = model_under_test(ctx)
    names = sorted(set(pred.affordance), key=ctx.ds.affordances.index)
    cal = pred.where(("calib",))
    r_cal, y_cal, m_cal = _matrix(cal, names)
    tau = ctx.cfg.tau
    alphas = sorted(set(ctx.cfg.alphas) | {ctx.cfg.alpha})
    levels: dict[str, dict] = {}
    # scores that share their value with another calib score of the same axis (what breaks exact coverage),
    # and where r = clip(λ, 0, 1) would have put them (the score before contract a4d.fused/v2)
    tied = sum(len(v) - len(np.unique(v)) for v in (cal.lam[cal.affordance == a] for a in names))
    ties = {"tied": tied / len(cal), "r_at_0": float(np.mean(cal.r == 0)),
            "r_at_1": float(np.mean(cal.r == 1))} if len(cal) else {}
    proof: dict[str, Any] = {}
    for a in alphas:
        th = cf.fit_thresholds(r_cal, y_cal, m_cal, names, a)
        levels[str(a)] = {"thresholds": th.to_dict(), "splits": {}}
        for s, splits in SPLITS.items():
            p = pred.where(splits)
            if len(p):
                v = levels[str(a)]["splits"][s] = evaluate_level(th, p, names, tau)
                if s == "A" and len(cal):  # exchangeable with calib by object: the by-object interval too
                    ri = resplit_interval(cal, p, names, a)
                    v["resplit_interval"], v["within_resplit"] = ri, bool(ri[0] <= v["coverage"] <= ri[1])
        if a == ctx.cfg.alpha:
            # the runtime's form: the same sets folded into the isotonic tables; same flags on every test row?
            from .models import fit_isotonic

            tables, _ = fit_isotonic(pred, names)
            folded = cf.fold_into_tables(tables, th, tau)
            p = pred.where(("test_A", "test_C"))
            r, _, _ = _matrix(p, names)
            k = np.array([names.index(x) for x in p.affordance], np.int64)
            rows = np.arange(len(p))
            graph_rule = iso_uncertain(calibrate(r, folded), tau)[rows, k]
            reference = cf.uncertain(r, th)[rows, k]
            proof = {"rows": len(p), "mismatches": int(np.sum(graph_rule != reference)), "tau": tau, "alpha": a}
    return {"source": source, "score": CALIBRATION_FIT, "alpha": ctx.cfg.alpha, "alphas": alphas, "levels": levels,
            "calib_n": len(cal),
            "ties": ties, "fold_check": proof, "affordances": names}


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "model": ctx.model_files_key(), "arch": ctx.arch, "init": ctx.init_key,
              "params": ctx.train_params(ctx.variant), "tau": ctx.cfg.tau, "alphas": sorted(ctx.cfg.alphas),
              "alpha": ctx.cfg.alpha, "score": CALIBRATION_FIT, "intervals": "beta-binomial, re-split by object"}
    return ctx.cached("conformal", inputs, lambda: compute(ctx))
