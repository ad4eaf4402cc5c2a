"""Per-axis isotonic calibration on a held-out split (sklearn; the ``train`` extra).

The tables are fitted on float32 λ exactly as the pipeline produces it — the unclipped
projection, not r = clip(λ, 0, 1), so no mass of calibration scores ties at the clip — and
the graph applies them to λ (``method.calibrate``, contract ``a4d.fused/v2``), reproducing
``IsotonicRegression.predict`` (docs/design.md §2, §4). The calibration split
must share no object and no image with the training split: we refuse otherwise.
``calibration = "conformal"`` also fits split-conformal sets on the same split and folds
them into the tables (``a4d_edge/conformal.py``): same bundle, same graph, the uncertain
flag then means "the conformal set holds both labels".
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dataset import Dataset
from .errors import UserInputError
from .method import AxisSet, CalibrationTables, expected_calibration_error, l2_normalize, project, score
from .method import calibrate as calibrate_lambda

log = logging.getLogger(__name__)


def check_disjoint(ds: Dataset, calib_split: str = "calib", train_split: str = "train") -> None:
    train, calib = ds.split(train_split), ds.split(calib_split)
    if not calib:
        raise UserInputError(f"{ds.root}: no records in the calibration split {calib_split!r}")
    shared_images = {r.image for r in train} & {r.image for r in calib}
    shared_objects = ({r.object_id for r in train} & {r.object_id for r in calib}) - {""}
    if shared_images or shared_objects:
        ex = sorted(shared_images or shared_objects)[:3]
        raise UserInputError(f"{ds.root}: calibration split {calib_split!r} is not disjoint from {train_split!r} "
                         f"({len(shared_images)} shared images, {len(shared_objects)} shared objects, e.g. {ex}); "
                         "calibrating on training data would make the probabilities overconfident")


def fit_tables(lam: np.ndarray, y: np.ndarray, mask: np.ndarray,
               min_samples: int = 4) -> tuple[CalibrationTables, list[str]]:
    """One isotonic regression per axis on float32 λ [N, K] (unclipped: knots may lie outside
    [0, 1]); axes with too few samples (or one class) keep identity (η = clip(λ, 0, 1))."""
    from sklearn.isotonic import IsotonicRegression

    r = np.asarray(lam, np.float32)
    knots, notes = [], []
    for k in range(r.shape[1]):
        m = mask[:, k]
        rk, yk = r[m, k], y[m, k].astype(np.float32)
        if m.sum() < min_samples or len(np.unique(yk)) < 2:
            knots.append((np.array([0.0, 1.0], np.float32), np.array([0.0, 1.0], np.float32)))
            notes.append(f"identity ({int(m.sum())} samples, {len(np.unique(yk))} classes)")
            continue
        iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0, increasing=True).fit(rk, yk)
        knots.append((iso.X_thresholds_.astype(np.float32), iso.y_thresholds_.astype(np.float32)))
        notes.append(f"isotonic on {int(m.sum())} samples, {len(iso.X_thresholds_)} knots")
    return CalibrationTables.from_knots(knots), notes


@dataclass
class CalibrationResult:
    tables: CalibrationTables
    notes: list[str]
    ece_before: dict = field(default_factory=dict)   # split → ECE of r = clip(λ, 0, 1) as a probability
    ece_after: dict = field(default_factory=dict)    # split → ECE of η
    n: dict = field(default_factory=dict)

    def provenance(self) -> dict:
        return {"method": "isotonic", "fit_split": "calib", "fit_on": "lambda", "notes": self.notes,
                "ece_before": self.ece_before, "ece_after": self.ece_after, "n": self.n}


def conformal_tables(z_by_image: dict[str, np.ndarray], ds: Dataset, axes: AxisSet, res: CalibrationResult,
                     alpha: float, tau: float) -> tuple[CalibrationTables, dict]:
    """The isotonic tables of ``res`` with split-conformal sets (level ``alpha``, fitted on ``calib``)
    folded in for ``tau``; and the provenance for the bundle manifest.

    Axes without calibration records keep their table (no set can be fitted) and say so.
    """
    from .conformal import fit_thresholds, fold_into_tables

    if not 0.0 < alpha < 1.0:
        raise UserInputError(f"--alpha must lie in (0, 1), got {alpha}")
    lam, y, mask = split_scores(z_by_image, ds, axes, "calib")
    th = fit_thresholds(lam, y, mask, axes.names, alpha)
    keep = [not mask[:, k].any() for k in range(axes.k)]
    tables = fold_into_tables(res.tables, th, tau, keep=keep)
    prov = {**res.provenance(), "method": "conformal", "alpha": alpha, "tau_folded": tau,
            "conformal": th.to_dict(), "not_conformal": [n for n, kp in zip(axes.names, keep, strict=True) if kp],
            "rule": "uncertain ⇔ the label-conditional split-conformal set at level alpha holds both labels; "
                    "folded into the isotonic tables for tau_folded: leave the runtime's tau unset"}
    return tables, prov


def split_scores(z_by_image: dict[str, np.ndarray], ds: Dataset, axes: AxisSet, split: str):
    """λ [N, K] (float32, unclipped: what tables and conformal sets are fitted on), labels [N, K]
    and a mask of which (image, axis) pairs are labelled."""
    recs = [r for r in ds.split(split) if r.affordance in axes.names]
    images = sorted({r.image for r in recs})
    idx = {im: i for i, im in enumerate(images)}
    y = np.zeros((len(images), axes.k), np.float32)
    mask = np.zeros((len(images), axes.k), bool)
    for r in recs:
        k = axes.names.index(r.affordance)
        y[idx[r.image], k] = r.label
        mask[idx[r.image], k] = True
    if not images:
        return np.zeros((0, axes.k), np.float32), y, mask
    z = l2_normalize(np.stack([z_by_image[im] for im in images]))
    return project(z, axes), y, mask


def calibrate(z_by_image: dict[str, np.ndarray], ds: Dataset, axes: AxisSet,
              report_splits=("calib", "test_A", "test_C")) -> CalibrationResult:
    check_disjoint(ds)
    lam, y, mask = split_scores(z_by_image, ds, axes, "calib")
    tables, notes = fit_tables(lam, y, mask)
    res = CalibrationResult(tables, notes)
    for split in report_splits:
        ls, ys, ms = split_scores(z_by_image, ds, axes, split)
        if ms.sum() == 0:
            continue
        res.ece_before[split] = expected_calibration_error(score(ls)[ms], ys[ms])
        res.ece_after[split] = expected_calibration_error(calibrate_lambda(ls, tables)[ms], ys[ms])
        res.n[split] = int(ms.sum())
    warn_if_worse(res)
    return res


def warn_if_worse(res: CalibrationResult, tolerance: float = 0.005) -> list[str]:
    """A WARNING naming the fix for every held-out split whose ECE the tables made worse; those splits."""
    worse = [s for s in res.ece_after if s != "calib" and res.ece_after[s] > res.ece_before[s] + tolerance]
    for s in worse:
        log.warning("calibration made held-out %s worse: ECE %.3f before, %.3f after (%d labels; calib %d): the "
                    "calib split is too small or unlike %s; add calib objects (a larger `a4d-edge world generate "
                    "--objects`, or more labels of calib objects) and calibrate again, or keep the previous bundle",
                    s, res.ece_before[s], res.ece_after[s], res.n.get(s, 0), res.n.get("calib", 0), s)
    return worse


def reliability_diagram(z_by_image, ds: Dataset, axes: AxisSet, tables: CalibrationTables, path,
                        split: str = "test_A", bins: int = 10, title: str = "") -> Path:
    """Before/after reliability diagram as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lam, y, mask = split_scores(z_by_image, ds, axes, split)
    if mask.sum() == 0:
        lam, y, mask = split_scores(z_by_image, ds, axes, "calib")
        split = "calib"
    fig, ax = plt.subplots(figsize=(5, 5))
    edges = np.linspace(0, 1, bins + 1)
    for name, p in (("raw score r", score(lam)[mask]), ("calibrated η", calibrate_lambda(lam, tables)[mask])):
        yy = y[mask]
        idx = np.clip(np.digitize(p, edges[1:-1], right=True), 0, bins - 1)
        xs, ys = [], []
        for b in range(bins):
            m = idx == b
            if m.any():
                xs.append(p[m].mean())
                ys.append(yy[m].mean())
        ece = expected_calibration_error(p, yy, bins)
        ax.plot(xs, ys, "o-", label=f"{name} (ECE {ece:.3f})")
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect")
    ax.set_xlabel("predicted probability")
    ax.set_ylabel("observed frequency")
    ax.set_title(title or f"reliability on {split} (synthetic data)" if ds.meta.get("synthetic")
                 else f"reliability on {split}")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
