import json
import shutil

import numpy as np
import pytest

pytest.importorskip("sklearn")
pytest.importorskip("torch")

from a4d_edge.calibrate import calibrate, check_disjoint, fit_tables, reliability_diagram
from a4d_edge.dataset import load_dataset
from a4d_edge.method import expected_calibration_error

pytestmark = pytest.mark.torch


def test_isotonic_tables_reduce_ece_on_miscalibrated_scores():
    rng = np.random.default_rng(0)
    r = rng.uniform(0, 1, (2000, 2)).astype(np.float32)
    y = (rng.uniform(0, 1, r.shape) < r ** 3).astype(np.float32)  # r overstates the probability
    tables, notes = fit_tables(r[:1000], y[:1000], np.ones((1000, 2), bool))
    before = expected_calibration_error(r[1000:], y[1000:])
    after = expected_calibration_error(tables.apply(r[1000:]), y[1000:])
    assert after < before * 0.5
    assert all("isotonic" in n for n in notes)


def test_tables_are_fitted_on_unclipped_lambda_as_sklearn_fits_it():
    """No clip before the fit: knots reach beyond [0, 1] and η = method.calibrate(λ) is sklearn's predict on λ."""
    from sklearn.isotonic import IsotonicRegression

    from a4d_edge.method import calibrate as calibrate_lambda
    from a4d_edge.method import score

    rng = np.random.default_rng(2)
    lam = rng.normal(0.5, 0.7, (1500, 1)).astype(np.float32)
    y = (rng.uniform(0, 1, lam.shape) < 1 / (1 + np.exp(-4 * (lam - 0.5)))).astype(np.float32)
    tables, _ = fit_tables(lam, y, np.ones(lam.shape, bool))
    assert tables.x.min() < 0 and tables.x.max() > 1
    assert np.mean(score(lam) == 0) + np.mean(score(lam) == 1) > 0.2, "r would tie many scores at the clip"
    iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0).fit(lam[:, 0], y[:, 0])
    grid = np.concatenate([lam[:, 0], np.linspace(-5, 6, 2001, dtype=np.float32)])[:, None]
    assert np.max(np.abs(calibrate_lambda(grid, tables)[:, 0] - iso.predict(grid[:, 0]))) <= 1e-6


def test_refuses_a_calibration_split_that_overlaps_training(shapes_dataset, tmp_path):
    ds_dir = tmp_path / "ds"
    shutil.copytree(shapes_dataset, ds_dir)
    lines = (ds_dir / "labels.jsonl").read_text().splitlines()
    first_train = json.loads(next(line for line in lines if '"train"' in line))
    first_train["split"] = "calib"
    (ds_dir / "labels.jsonl").write_text("\n".join(lines + [json.dumps(first_train)]) + "\n")
    with pytest.raises(ValueError, match="not disjoint"):
        check_disjoint(load_dataset(ds_dir))


def test_calibration_on_a_trained_tiny_model_and_diagram(shapes_dataset, tmp_path):
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.train.trainer import embed_dataset, prompts_for

    ds = load_dataset(shapes_dataset)
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=0))
    axes = bb.axes(prompts_for(ds.affordances, "a photo of an object that is {word}"))
    z = embed_dataset(bb, ds)
    res = calibrate(z, ds, axes)
    assert res.tables.k == axes.k
    assert res.ece_after["calib"] <= res.ece_before["calib"]
    png = reliability_diagram(z, ds, axes, res.tables, tmp_path / "rel.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
