"""The report's conformal intervals: the beta-binomial one for independent crops, the by-object re-split one.

Scores are synthetic λ, so these run in seconds; the report test runs the section end to end.
"""

from __future__ import annotations

import numpy as np
import pytest

from a4d_edge import conformal as cf
from a4d_edge.evaluation.conformal_eval import _coverage, _matrix, predicted_interval, resplit_interval
from a4d_edge.evaluation.metrics import Predictions

NAMES = ["a", "b"]


def _preds(rng, objects: int, views: int, split: str, spread: float, start: int = 0) -> Predictions:
    """Each object has one label per affordance and ``views`` crops whose λ share an object effect."""
    rows = []
    for o in range(start, start + objects):
        for k, a in enumerate(NAMES):
            y = int(rng.integers(0, 2))
            effect = rng.normal(0.5 + (y - 0.5) * 0.6, spread)
            for v in range(views):
                rows.append((split, a, f"o{o}", "c", f"o{o}_{k}_{v}.png", y, effect + rng.normal(0, 0.05)))
    cols = list(zip(*rows, strict=True))
    return Predictions(*(np.array(c, dtype=object) for c in cols[:5]), np.array(cols[5], np.int64),
                       np.array(cols[6], np.float32))


def _intervals(views: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_obj = 600 // views
    cal, test = _preds(rng, n_obj, views, "calib", 0.35), _preds(rng, n_obj, views, "test_A", 0.35, start=n_obj)
    r, y, mk = _matrix(cal, NAMES)
    th = cf.fit_thresholds(r, y, mk, NAMES, 0.1)
    return predicted_interval(th, test, NAMES), resplit_interval(cal, test, NAMES, 0.1, draws=200), \
        _coverage(th, test, NAMES)


def test_the_by_object_interval_is_wider_when_an_objects_crops_move_together():
    (b_lo, b_hi), (r_lo, r_hi), _ = _intervals(views=5)
    assert (r_hi - r_lo) > 1.4 * (b_hi - b_lo)


def test_with_one_crop_per_object_both_intervals_agree():
    (b_lo, b_hi), (r_lo, r_hi), cov = _intervals(views=1)
    width = b_hi - b_lo
    assert abs((r_hi - r_lo) - width) < 0.5 * width
    assert abs((r_lo + r_hi) / 2 - (b_lo + b_hi) / 2) < 0.5 * width
    assert b_lo - 0.02 <= cov <= b_hi + 0.02


@pytest.mark.parametrize("views", [1, 5])
def test_the_by_object_interval_holds_split_conformals_promise(views):
    (_, _), (r_lo, r_hi), _ = _intervals(views, seed=3)
    assert r_lo < 0.9 < r_hi + 1 / 60  # 1 − α inside, up to the 1/(n + 1) excess of split conformal
