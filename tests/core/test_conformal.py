"""Conformal sets: coverage as promised, and the same decisions through the graph's own tables.

The runtime never learns about conformal prediction: a4d_edge.conformal folds the sets into
the isotonic tables so that the graph's ``τ < η < 1 − τ`` is the conformal rule. These
tests prove it against the numpy reference on every float32 boundary case (scores are the
unclipped λ, far outside [0, 1] too), then through the committed toy fused graphs (contract
v2, and v1 served by the engine's compatibility rule) with the folded head fed.
"""

from __future__ import annotations

import numpy as np
import pytest

from a4d_edge import conformal as cf
from a4d_edge.method import CalibrationTables, calibrate
from a4d_edge.method import uncertain as graph_rule

F32 = np.float32


def _scores(rng, n, shift=1.2):
    """Binary labels and scores λ (unclipped: many outside [0, 1]) that separate them imperfectly."""
    y = rng.integers(0, 2, n)
    lam = rng.normal(0.5 + (y - 0.5) * shift * 0.5, 0.35).astype(F32)
    return lam[:, None], y[:, None]


def test_each_class_is_covered_at_least_one_minus_alpha_over_calibration_draws():
    rng = np.random.default_rng(0)
    alpha, n_cal = 0.1, 150
    cover = {0: [], 1: []}
    for _ in range(300):
        r, y = _scores(rng, n_cal)
        th = cf.fit_thresholds(r, y, np.ones_like(y, bool), ["a"], alpha)
        rt, yt = _scores(rng, 400)
        c = cf.covered(rt, yt, th)[:, 0]
        for k in (0, 1):
            cover[k].append(c[yt[:, 0] == k].mean())
    for k in (0, 1):
        mean = float(np.mean(cover[k]))
        # split conformal without ties: 1 − α ≤ E[coverage] ≤ 1 − α + 1/(n + 1) (up to Monte Carlo error)
        assert 1 - alpha - 0.005 <= mean <= 1 - alpha + 1 / (n_cal / 2 + 1) + 0.005, (k, mean)


def test_too_few_calibration_scores_keep_both_labels():
    th = cf.fit_thresholds(np.array([[0.9], [0.8], [0.1]], F32), np.array([[1], [1], [0]]),
                           np.ones((3, 1), bool), ["a"], 0.1)
    assert th.lo[0] == -np.inf and th.hi[0] == np.inf
    assert cf.uncertain(np.array([[0.0], [0.5], [1.0]], F32), th).all()


def test_thresholds_are_calibration_scores_and_sets_follow_them():
    r = np.array([[0.1], [0.2], [0.3], [0.7], [0.8], [0.9]], F32)
    y = np.array([[0], [0], [0], [1], [1], [1]])
    th = cf.fit_thresholds(r, y, np.ones_like(y, bool), ["a"], 0.25)  # q = ⌈0.75 · 4⌉ = 3 of 3 per class
    assert th.hi[0] == F32(0.3) and th.lo[0] == F32(0.7)
    has1, has0 = cf.prediction_sets(np.array([[0.3], [0.5], [0.7]], F32), th)
    assert has0[:, 0].tolist() == [True, False, False] and has1[:, 0].tolist() == [False, False, True]


def _boundary_grid(*values) -> np.ndarray:
    """λ on a fine grid over [−1, 2], far outside it, and the float32 neighbours of every threshold and knot."""
    pts = [np.linspace(-1, 2, 30001, dtype=F32), np.array([-1e6, -50.0, -3.0, 3.0, 50.0, 1e6], F32)]
    for v in values:
        if np.isfinite(v):
            v32 = F32(v)
            pts.append(np.array([np.nextafter(v32, F32(-np.inf)), v32, np.nextafter(v32, F32(np.inf))], F32))
    return np.concatenate(pts).astype(F32)[:, None]


@pytest.mark.parametrize("case", range(60))
def test_folded_tables_give_the_conformal_rule_exactly(case):
    rng = np.random.default_rng(case)
    m = int(rng.integers(2, 10))
    # knots of a table fitted on λ: inside [0, 1] or beyond it (every third case), as fitting on λ gives
    x = np.sort(rng.uniform(-0.8, 1.8, m) if case % 3 == 0 else rng.uniform(0, 1, m)).astype(F32)
    x[0] = min(x[0], 0.0) if case % 2 else x[0]
    yk = np.sort(rng.uniform(0, 1, m)).astype(F32)
    tables = CalibrationTables.from_knots([(x, yk)])
    tau = float(rng.choice([0.05, 0.1, 0.2, 0.3, 0.45]))
    lo, hi = sorted(float(v) for v in rng.uniform(-1.2, 2.2, 2))
    lo, hi = {1: (hi, lo), 2: (-np.inf, hi), 3: (lo, np.inf), 4: (-np.inf, np.inf), 5: (lo, lo)}.get(case % 6, (lo, hi))
    th = cf.ConformalThresholds(("a",), np.array([lo], F32), np.array([hi], F32), 0.1, (50,), (50,))
    folded = cf.fold_into_tables(tables, th, tau)
    r = _boundary_grid(lo, hi, *x)
    eta = calibrate(r, folded)
    assert np.array_equal(graph_rule(eta, tau), cf.uncertain(r, th))
    # the side agrees too: η ≥ 1 − τ where the set is {1}, η ≤ τ where it is {0}
    has1, has0 = cf.prediction_sets(r, th)
    t, u = F32(tau), F32(1) - F32(tau)
    assert (eta[has1 & ~has0] >= u).all() and (eta[has0 & ~has1] <= t).all()
    # and η stays the isotonic value wherever the isotonic state already is the conformal one
    iso = calibrate(r, tables)
    iso_state = np.where(iso >= u, 1, np.where(iso <= t, 0, 2))
    conf_state = np.where(has1 & has0, 2, np.where(has1, 1, np.where(has0, 0, -1)))
    same = (iso_state == conf_state) & (np.abs(iso - t) > 1e-4) & (np.abs(iso - u) > 1e-4)
    assert np.max(np.abs(eta - iso)[same], initial=0) < 1e-5


@pytest.mark.parametrize("contract", ["v2", "v1"])
def test_the_graph_and_the_runtime_engine_apply_the_folded_head_as_the_reference(contract, tmp_path):
    """Fed through the committed toy graph with the runtime's engine, as a signed bundle; the v1 graph
    (which clips λ before its tables) is served through the engine's compatibility rule."""
    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey, TrustedKeys
    from a4d_edge.runtime.engine import Head, InferenceEngine
    from helpers.runtime import save_pub
    from helpers.toy import SIZE, TOY_GRAPH, TOY_GRAPH_V1, toy_head

    eng = InferenceEngine(TOY_GRAPH if contract == "v2" else TOY_GRAPH_V1)
    assert eng.info.contract == f"a4d.fused/{contract}"
    axes, _ = toy_head()
    # a table as fitting on λ makes it: knots beyond [0, 1], where a clip before the table would change η
    tables = CalibrationTables.from_knots([(np.array([-0.6, 0.3, 0.5, 0.7, 1.5]),
                                            np.array([0.0, 0.2, 0.5, 0.8, 1.0]))] * axes.k)
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (400, SIZE, SIZE, 3), dtype=np.uint8)
    r = eng.run(images, Head(axes, tables), 0.1)["lambda"]
    y = (rng.uniform(0, 1, r.shape) < calibrate(r, tables)).astype(np.int64)  # labels that follow η, noisily
    th = cf.fit_thresholds(r[:200], y[:200], np.ones((200, axes.k), bool), axes.names, 0.2)
    tau = 0.15
    folded = cf.fold_into_tables(tables, th, tau)
    key = SigningKey.generate()
    b = B.build(axes, folded, prompts=None, encoder_fingerprint=eng.info.fingerprint, version=2, key=key,
                tau_default=tau, calibration={"method": "conformal", "alpha": 0.2})
    got = B.verify(B.read(B.write(b, tmp_path / "c.a4db")), TrustedKeys.load([save_pub(key, tmp_path / "k.pub")]))
    out = eng.run(images[200:], Head(got.axes, got.tables, got.version), got.tau_default)
    want = cf.uncertain(out["lambda"], th)
    np.testing.assert_array_equal(out["prob"], calibrate(out["lambda"], got.tables))
    assert np.array_equal(out["uncertain"], want)
    assert 0 < want.mean() < 1  # both kinds of decision happened
    outside = (out["lambda"] < 0) | (out["lambda"] > 1)
    assert outside.any() and (folded.x.min() < 0 or folded.x.max() > 1), "the case a clip would change"


def test_calibrate_builds_conformal_tables_for_a_dataset(shapes_dataset):
    pytest.importorskip("torch")
    pytest.importorskip("sklearn")
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.calibrate import calibrate as fit_calibration
    from a4d_edge.calibrate import conformal_tables, split_scores
    from a4d_edge.dataset import load_dataset
    from a4d_edge.train.trainer import embed_dataset, prompts_for

    ds = load_dataset(shapes_dataset)
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=0))
    axes = bb.axes(prompts_for(ds.affordances, "a photo of an object that is {word}"))
    z = embed_dataset(bb, ds)
    res = fit_calibration(z, ds, axes)
    tables, prov = conformal_tables(z, ds, axes, res, alpha=0.2, tau=0.1)
    assert prov["method"] == "conformal" and set(prov["conformal"]["axes"]) == set(axes.names)
    lam, _, mask = split_scores(z, ds, axes, "test_A")
    th = cf.fit_thresholds(*split_scores(z, ds, axes, "calib"), axes.names, 0.2)
    assert np.array_equal(graph_rule(calibrate(lam, tables), 0.1)[mask], cf.uncertain(lam, th)[mask])
