"""The fused graph against the numpy reference, with a toy ONNX encoder (no torch)."""

import numpy as np
import onnxruntime as ort
import pytest

from a4d_edge import method as m
from a4d_edge.preprocess import PreprocessCfg, normalize

onnx = pytest.importorskip("onnx")
from a4d_edge.export.graph import HEAD_INPUTS, OUTPUTS, build_fused, metadata, onnx_fingerprint
from a4d_edge.export.toy import toy_encoder
from a4d_edge.runtime.engine import Head, InferenceEngine

pytestmark = pytest.mark.torch

SIZE, DIM = 32, 12


def toy_features(images, cfg, enc):
    sess = ort.InferenceSession(enc.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {"pixels": normalize(images, cfg)})[0]


def random_head(rng, k, knots=7, lo=-1.0, hi=2.0):
    """Random axes and tables; knots in [lo, hi] (tables fitted on λ reach beyond [0, 1])."""
    axes = m.AxisSet.from_text_embeddings([f"a{i}" for i in range(k)], rng.normal(size=(k, DIM)),
                                          rng.normal(size=(k, DIM)))
    tabs = []
    for _ in range(k):
        nk = int(rng.integers(1, knots + 1))
        x = np.sort(rng.uniform(lo, hi, nk)).astype(np.float32)
        x = np.unique(x)
        y = np.sort(rng.uniform(0, 1, len(x))).astype(np.float32)
        tabs.append((x, y))
    return axes, m.CalibrationTables.from_knots(tabs)


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    rng = np.random.default_rng(0)
    cfg = PreprocessCfg(size=SIZE)
    enc = toy_encoder(SIZE, DIM, seed=1)
    axes, tables = random_head(rng, 8)
    model = build_fused(enc, cfg, axes, tables, fingerprint=onnx_fingerprint(enc), tau_default=0.2, bundle_version=3)
    path = tmp_path_factory.mktemp("g") / "fused.onnx"
    onnx.save(model, path)
    return path, enc, cfg, axes, tables


def test_contract_names_and_metadata(fused):
    path, enc, cfg, axes, _ = fused
    model = onnx.load(path)
    inputs = [i.name for i in model.graph.input]
    assert inputs[:6] == ["image", "tau", *HEAD_INPUTS]
    assert [o.name for o in model.graph.output] == list(OUTPUTS)
    inits = {t.name for t in model.graph.initializer}
    assert {"tau", *HEAD_INPUTS} <= inits, "head inputs must carry built-in defaults"
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input}
    assert dims["axis_pos"] == ["K", DIM] and dims["calib_x"] == ["K", "M"] and dims["image"] == ["N", SIZE, SIZE, 3]
    meta = metadata(model)
    assert meta["a4d.contract"] == "a4d.fused/v2"
    assert meta["a4d.encoder_fingerprint"] == onnx_fingerprint(enc)
    assert meta["a4d.bundle_version"] == "3"
    eng = InferenceEngine(path)
    assert eng.info.affordances == axes.names and eng.info.preprocess == cfg


def _check_against_reference(out, feats, axes, tables, tau):
    ref = m.predict(feats, axes, tables, tau)
    np.testing.assert_allclose(out["embedding"], ref.embedding, atol=1e-6)
    np.testing.assert_allclose(out["lambda"], ref.lam, atol=1e-5)
    np.testing.assert_allclose(out["sim_pos"], ref.sim_pos, atol=1e-6)
    # η from the graph equals the reference applied to the graph's own λ exactly: iso(λ), no clip
    np.testing.assert_array_equal(out["prob"], m.calibrate(out["lambda"], tables))
    np.testing.assert_allclose(out["prob"], ref.prob, atol=1e-4)
    np.testing.assert_array_equal(out["label"], m.decide(out["lambda"]))
    np.testing.assert_array_equal(out["uncertain"], m.uncertain(out["prob"], tau))


def test_builtin_head_matches_reference(fused):
    path, enc, cfg, axes, tables = fused
    rng = np.random.default_rng(5)
    images = rng.integers(0, 256, (6, SIZE, SIZE, 3), dtype=np.uint8)
    out = InferenceEngine(path).run(images)
    _check_against_reference(out, toy_features(images, cfg, enc), axes, tables, 0.2)


@pytest.mark.parametrize("k,batch", [(1, 1), (3, 5), (17, 2)])
def test_fed_head_with_other_k_matches_reference(fused, k, batch):
    path, enc, cfg, _, _ = fused
    rng = np.random.default_rng(k)
    axes, tables = random_head(rng, k, knots=12)
    images = rng.integers(0, 256, (batch, SIZE, SIZE, 3), dtype=np.uint8)
    eng = InferenceEngine(path)
    out = eng.run(images, Head(axes, tables), tau=0.3)
    assert out["prob"].shape == (batch, k)
    _check_against_reference(out, toy_features(images, cfg, enc), axes, tables, 0.3)
    # the built-in head is still there on the next run
    assert eng.run(images)["prob"].shape == (batch, 8)


def test_engine_refuses_wrong_inputs(fused):
    path, *_ = fused
    eng = InferenceEngine(path)
    with pytest.raises(ValueError, match="uint8"):
        eng.run(np.zeros((1, SIZE, SIZE, 3), np.float32))
    rng = np.random.default_rng(0)
    wrong = m.AxisSet.from_text_embeddings(["x"], rng.normal(size=(1, DIM + 1)), rng.normal(size=(1, DIM + 1)))
    with pytest.raises(ValueError, match="-D"):
        eng.run(np.zeros((1, SIZE, SIZE, 3), np.uint8), Head(wrong, m.CalibrationTables.identity(1)))


def test_the_graph_calibrates_lambda_outside_zero_one(fused):
    """Contract v2: λ beyond [0, 1] reaches tables whose knots lie beyond it (a clip would give other η)."""
    path, enc, cfg, _, _ = fused
    rng = np.random.default_rng(11)
    base = rng.normal(size=(4, DIM))  # close antonym and affordance embeddings: small ‖u‖ spreads λ widely
    axes = m.AxisSet.from_text_embeddings([f"a{i}" for i in range(4)], base + 0.15 * rng.normal(size=(4, DIM)),
                                          base + 0.15 * rng.normal(size=(4, DIM)))
    lam_range = [-1.5, -0.4, 0.1, 0.5, 0.9, 1.4, 2.5]
    tables = m.CalibrationTables.from_knots([(np.array(lam_range[1:-1]), np.array([0.0, 0.2, 0.5, 0.8, 1.0]))] * 4)
    images = rng.integers(0, 256, (64, SIZE, SIZE, 3), dtype=np.uint8)
    out = InferenceEngine(path).run(images, Head(axes, tables), tau=0.1)
    _check_against_reference(out, toy_features(images, cfg, enc), axes, tables, 0.1)
    lam = out["lambda"]
    outside = (lam < 0) | (lam > 1)
    assert outside.any(), "the toy features must put some λ outside [0, 1]"
    clipped = tables.apply(m.score(lam))
    assert np.any(out["prob"][outside] != clipped[outside]), "the graph must not clip λ before its tables"
