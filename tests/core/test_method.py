import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from a4d_edge import method as m

pytestmark = pytest.mark.lean


def random_axes(rng, k, d):
    return m.AxisSet.from_text_embeddings([f"a{i}" for i in range(k)], rng.normal(size=(k, d)), rng.normal(size=(k, d)))


def test_lambda_is_zero_at_antonym_and_one_at_affordance():
    rng = np.random.default_rng(0)
    axes = random_axes(rng, 5, 32)
    lam_neg = m.project(axes.axis_neg, axes)
    lam_pos = m.project(axes.axis_pos, axes)
    np.testing.assert_allclose(np.diag(lam_neg), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.diag(lam_pos), 1.0, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 9), d=st.integers(2, 64))
def test_decision_equals_cosine_comparison(seed, k, d):
    rng = np.random.default_rng(seed)
    axes = random_axes(rng, k, d)
    z = m.l2_normalize(rng.normal(size=(16, d)))
    lam = m.project(z, axes)
    sp, sn = m.similarities(z, axes)
    # Away from float32 rounding at the boundary the two must agree exactly.
    clear = np.abs(sp - sn) > 1e-5
    assert np.array_equal(m.decide(lam)[clear], (sp > sn)[clear])
    # and the identity λ − ½ = (cos_a − cos_ā) / ‖u‖² holds numerically
    err = np.abs((lam - 0.5) - (sp - sn) / axes.sq_norm)
    assert np.all(err <= 1e-5 / axes.sq_norm)


def _fit_sklearn(rng, n, ties=False):
    from sklearn.isotonic import IsotonicRegression

    r = rng.uniform(0, 1, n).astype(np.float32)
    if ties:
        r = np.round(r * 8) / 8
        r = r.astype(np.float32)
    y = (rng.uniform(0, 1, n) < r).astype(np.float32)
    iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0).fit(r, y)
    return iso


@pytest.mark.parametrize("seed", range(12))
def test_table_application_equals_sklearn_predict(seed):
    pytest.importorskip("sklearn")
    rng = np.random.default_rng(seed)
    isos = [_fit_sklearn(rng, int(rng.integers(3, 300)), ties=bool(seed % 2)) for _ in range(4)]
    tables = m.CalibrationTables.from_knots([(i.X_thresholds_, i.y_thresholds_) for i in isos])
    # random data, exact knots (ties), and out-of-range inputs
    r = rng.uniform(-0.5, 1.5, size=(500, 4)).astype(np.float32)
    r[:20] = np.stack([i.X_thresholds_[rng.integers(0, len(i.X_thresholds_), 20)] for i in isos], 1)
    r[20:25] = -3.0
    r[25:30] = 7.0
    got = tables.apply(r)
    want = np.stack([iso.predict(r[:, j]) for j, iso in enumerate(isos)], 1)
    assert np.max(np.abs(got - want)) <= 1e-6


def test_single_knot_table_is_constant():
    t = m.CalibrationTables.from_knots([(np.array([0.3]), np.array([0.7]))])
    np.testing.assert_array_equal(t.apply(np.array([[0.0], [0.3], [1.0]], np.float32)),
                                  np.full((3, 1), 0.7, np.float32))


def test_identity_table_returns_scores():
    t = m.CalibrationTables.identity(3)
    r = np.random.default_rng(1).uniform(0, 1, (10, 3)).astype(np.float32)
    np.testing.assert_allclose(t.apply(r), r, atol=1e-7)


def test_uncertain_band():
    p = np.array([[0.05, 0.1, 0.11, 0.5, 0.89, 0.9, 0.95]], np.float32)
    assert m.uncertain(p, 0.1).tolist() == [[False, False, True, True, True, False, False]]
    with pytest.raises(ValueError, match="tau"):
        m.uncertain(p, 0.5)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_in_tables_is_refused(bad):
    x = np.array([[0.0, 0.5, 1.0]])
    y = np.array([[0.0, bad, 1.0]])
    with pytest.raises(ValueError, match="NaN"):
        m.CalibrationTables(x, y)


def test_wrong_embedding_dimension_is_refused():
    rng = np.random.default_rng(0)
    axes = random_axes(rng, 2, 8)
    with pytest.raises(ValueError, match=r"\[N, 8\]"):
        m.predict(rng.normal(size=(3, 9)), axes, m.CalibrationTables.identity(2), 0.1)


def test_ece_is_zero_for_perfect_calibration_and_positive_otherwise():
    p = np.array([0.0, 0.0, 1.0, 1.0])
    assert m.expected_calibration_error(p, [0, 0, 1, 1]) == 0.0
    assert m.expected_calibration_error(p, [1, 1, 0, 0]) == 1.0


# ---------------------------------------------------------------- η = iso(λ) (contract a4d.fused/v2)

def _wild_lambda(rng, n, k):
    """λ in every regime: inside [0, 1], just outside, far outside, exactly 0 and 1, and ±1e30."""
    lam = np.concatenate([rng.uniform(-0.2, 1.2, (n, k)), rng.normal(0.5, 5.0, (n, k)),
                          rng.uniform(-1e6, 1e6, (n // 4 + 1, k))]).astype(np.float32)
    lam[:4] = np.array([0.0, 1.0, -1e30, 1e30], np.float32)[:, None]
    lam[4:6] = np.array([np.nextafter(np.float32(0), np.float32(-1)), np.nextafter(np.float32(1), np.float32(2))],
                        np.float32)[:, None]
    return lam


def _tables_fitted_on_r(rng, k):
    """Old tables: sklearn on r = clip(λ, 0, 1) with ties at the clip, as every bundle before v2 was made."""
    pytest.importorskip("sklearn")
    from sklearn.isotonic import IsotonicRegression

    knots = []
    for _ in range(k):
        r = m.score(rng.normal(0.5, 0.6, int(rng.integers(5, 400))).astype(np.float32))
        y = (rng.uniform(0, 1, r.size) < r).astype(np.float32)
        iso = IsotonicRegression(out_of_bounds="clip", y_min=0.0, y_max=1.0).fit(r, y)
        knots.append((iso.X_thresholds_, iso.y_thresholds_))
    return m.CalibrationTables.from_knots(knots)


def _shipped_tables():
    from pathlib import Path

    from a4d_edge import bundle as B
    from a4d_edge.keys import TrustedKeys

    root = Path(__file__).resolve().parents[2] / "models" / "default"
    if not (root / "bundle.a4db").is_file():
        pytest.skip("no shipped default bundle")
    return B.verify(B.read(root / "bundle.a4db"), TrustedKeys.load([root / "demo_key.pub"])).tables


@pytest.mark.parametrize("seed", range(8))
def test_old_tables_give_the_same_eta_on_lambda_as_on_the_clipped_score(seed):
    """Knots inside [0, 1] ⇒ clamping λ to [x_0, x_last] is clip-then-clamp: bit for bit, every λ."""
    rng = np.random.default_rng(seed)
    tables = m.CalibrationTables.identity(3) if seed == 0 else _tables_fitted_on_r(rng, 5)
    assert tables.x.min() >= 0 and tables.x.max() <= 1
    lam = _wild_lambda(rng, 400, tables.k)
    np.testing.assert_array_equal(m.calibrate(lam, tables), tables.apply(m.score(lam)))


def test_the_shipped_bundle_gives_the_same_eta_on_lambda_as_on_the_clipped_score():
    tables = _shipped_tables()
    assert tables.x.min() >= 0 and tables.x.max() <= 1, "fitted on r before contract v2"
    lam = _wild_lambda(np.random.default_rng(0), 2000, tables.k)
    np.testing.assert_array_equal(m.calibrate(lam, tables), tables.apply(m.score(lam)))


def test_tables_fitted_on_lambda_differ_from_the_clip_only_outside_it():
    """What v2 changes: a table with knots beyond [0, 1] reads λ there; inside [0, 1] nothing moves."""
    tables = m.CalibrationTables.from_knots([(np.array([-0.5, 0.2, 0.8, 1.6]), np.array([0.0, 0.1, 0.9, 1.0]))])
    lam = _wild_lambda(np.random.default_rng(1), 500, 1)
    new, old = m.calibrate(lam, tables), tables.apply(m.score(lam))
    inside = (lam >= 0) & (lam <= 1)
    np.testing.assert_array_equal(new[inside], old[inside])
    assert (new[lam < 0] < old[lam < 0]).any() and (new[lam > 1] > old[lam > 1]).any()
    assert new[lam <= -0.5].max() == 0.0 and new[lam >= 1.6].min() == 1.0


def test_predict_calibrates_lambda():
    rng = np.random.default_rng(4)
    axes = random_axes(rng, 3, 16)
    tables = m.CalibrationTables.from_knots([(np.array([-2.0, 0.5, 3.0]), np.array([0.0, 0.5, 1.0]))] * 3)
    z = rng.normal(size=(64, 16)) * 3
    ref = m.predict(z, axes, tables, 0.1)
    np.testing.assert_array_equal(ref.prob, m.calibrate(ref.lam, tables))
    np.testing.assert_array_equal(ref.uncertain, m.uncertain(ref.prob, 0.1))
