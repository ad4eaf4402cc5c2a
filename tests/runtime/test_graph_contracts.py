"""Graph contracts v1 and v2 on the runtime's engine: η = ``method.calibrate(λ)`` for every fed head.

A v2 graph computes η = iso(λ) itself. A v1 graph (the committed ``toy_fused_v1.onnx`` and the
shipped ``models/default/model.onnx``, both written by the v1 exporter) clips λ to [0, 1]
before its tables, so the engine recomputes ``prob`` and ``uncertain`` from the graph's own
``lambda`` whenever a head is fed. Everything is held to the numpy reference
(``method.predict`` on the graph's embedding, and on the toy encoder's numpy features where
onnx is installed), never to another graph. Tables with knots beyond [0, 1] — what fitting
on λ gives — are the case where the two contracts' arithmetic differs.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from a4d_edge import contract as C
from a4d_edge import method as m
from a4d_edge.runtime import backend_openvino
from a4d_edge.runtime.engine import Head, InferenceEngine
from helpers.toy import SIZE, TOY_GRAPH, TOY_GRAPH_V1, toy_head

pytestmark = pytest.mark.lean

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"
NO_OPENVINO = "the openvino extra is not installed here (pip install 'a4d-edge[openvino]')"
BACKENDS = [pytest.param("onnxruntime"),
            pytest.param("openvino", marks=pytest.mark.skipif(not backend_openvino.available(), reason=NO_OPENVINO))]


def lambda_tables(k: int) -> m.CalibrationTables:
    """Tables as fitting on λ makes them: knots beyond [0, 1]."""
    return m.CalibrationTables.from_knots([(np.array([-0.8, 0.3, 0.5, 0.7, 1.9]),
                                            np.array([0.0, 0.15, 0.5, 0.85, 1.0]))] * k)


def smooth_images(n: int, size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (n, 4, 4, 3)).astype(np.uint8)
    return np.ascontiguousarray(base.repeat(-(-size // 4), axis=1).repeat(-(-size // 4), axis=2)[:, :size, :size])


def raw_prob(path: Path, images: np.ndarray, head: Head, tau: float) -> np.ndarray:
    """What the graph itself computes (no engine): for a v1 graph, iso(clip(λ, 0, 1))."""
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"image": images, "tau": np.asarray(tau, np.float32), **head.feeds()}
    return np.asarray(sess.run(["prob"], feeds)[0])


def assert_served_as_method(out: dict[str, np.ndarray], head: Head, tau: float) -> None:
    # η is method.calibrate on the graph's λ, bit for bit; uncertain and state follow that η
    np.testing.assert_array_equal(out["prob"], m.calibrate(out["lambda"], head.tables))
    np.testing.assert_array_equal(out["uncertain"], m.uncertain(out["prob"], tau))
    np.testing.assert_array_equal(m.state(out["prob"], tau) == "uncertain", out["uncertain"])
    np.testing.assert_array_equal(out["label"], m.decide(out["lambda"]))
    # and the head's numpy reference from the graph's embedding
    ref = m.predict(out["embedding"], head.axes, head.tables, tau)
    np.testing.assert_allclose(out["lambda"], ref.lam, atol=1e-5)
    np.testing.assert_allclose(out["prob"], ref.prob, atol=1e-4)


def test_both_contracts_are_read_and_v2_is_written():
    assert C.GRAPH_CONTRACT == "a4d.fused/v2"
    assert InferenceEngine(TOY_GRAPH).info.contract == "a4d.fused/v2"
    assert not InferenceEngine(TOY_GRAPH).info.clips_lambda
    assert InferenceEngine(TOY_GRAPH_V1).info.clips_lambda
    if (DEFAULT / "model.onnx").is_file():
        assert InferenceEngine(DEFAULT / "model.onnx").info.contract == "a4d.fused/v1"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("path", [TOY_GRAPH, TOY_GRAPH_V1], ids=["v2", "v1"])
def test_a_lambda_fitted_head_is_served_as_method_on_both_contracts(path, backend):
    eng = InferenceEngine(path, threads=1, backend=backend)
    axes, _ = toy_head()
    head = Head(axes, lambda_tables(axes.k), version=2)
    images = smooth_images(96, SIZE, seed=4)
    out = eng.run(images, head, 0.1)
    assert_served_as_method(out, head, 0.1)
    lam = out["lambda"]
    outside = (lam < 0) | (lam > 1)
    assert outside.any(), "some λ must lie outside [0, 1] for the contracts to differ"
    clipped = head.tables.apply(m.score(lam))
    assert np.any(out["prob"][outside] != clipped[outside])
    if importlib.util.find_spec("onnx") is not None:  # the toy encoder's numpy reference, independent of any graph
        from a4d_edge.export.toy import toy_features
        from a4d_edge.preprocess import PreprocessCfg, normalize
        from helpers.toy import DIM, SEED

        cfg = PreprocessCfg(size=SIZE, interpolation="bilinear", resize_mode="squash")
        ref = m.predict(toy_features(normalize(images, cfg), DIM, SEED), head.axes, head.tables, 0.1)
        np.testing.assert_allclose(out["prob"], ref.prob, atol=1e-3)
        close = np.abs(ref.prob - 0.1) < 1e-4
        np.testing.assert_array_equal(out["uncertain"][~close], ref.uncertain[~close])


def test_a_v1_graph_alone_would_clip_so_the_engine_recomputes():
    """The compatibility rule is needed: the v1 graph's own η is iso(clip(λ)), not iso(λ)."""
    axes, _ = toy_head()
    head = Head(axes, lambda_tables(axes.k))
    images = smooth_images(96, SIZE, seed=4)
    served = InferenceEngine(TOY_GRAPH_V1).run(images, head, 0.1)
    graph_v1 = raw_prob(TOY_GRAPH_V1, images, head, 0.1)
    np.testing.assert_array_equal(graph_v1, head.tables.apply(m.score(served["lambda"])))
    assert np.any(graph_v1 != served["prob"])
    np.testing.assert_array_equal(raw_prob(TOY_GRAPH, images, head, 0.1), served["prob"])  # v2 needs no help


def test_a_v1_graph_without_a_fed_head_is_exact_by_the_identity():
    """Its built-in tables were fitted on r (knots in [0, 1]): iso(clip(λ)) == iso(λ) bit for bit."""
    axes, tables = toy_head()
    assert tables.x.min() >= 0 and tables.x.max() <= 1
    out = InferenceEngine(TOY_GRAPH_V1).run(smooth_images(96, SIZE, seed=4), None, 0.1)
    np.testing.assert_array_equal(out["prob"], m.calibrate(out["lambda"], tables))
    np.testing.assert_array_equal(out["uncertain"], m.uncertain(out["prob"], 0.1))


def _default_tables(axes: m.AxisSet, lam: np.ndarray) -> m.CalibrationTables:
    """Tables fitted on the default model's own λ (sklearn where installed, else a λ-range table)."""
    if importlib.util.find_spec("sklearn") is None:
        lo, hi = float(lam.min()), float(lam.max())
        return m.CalibrationTables.from_knots([(np.array([lo, 0.4, 0.6, hi]), np.array([0.0, 0.3, 0.7, 1.0]))] * axes.k)
    from a4d_edge.calibrate import fit_tables

    rng = np.random.default_rng(0)
    y = (rng.uniform(0, 1, lam.shape) < 1 / (1 + np.exp(-6 * (lam - 0.5)))).astype(np.float32)
    tables, _ = fit_tables(lam, y, np.ones(lam.shape, bool))
    return tables


@pytest.mark.skipif(not (DEFAULT / "model.onnx").is_file(), reason="no shipped default model")
def test_the_shipped_v1_model_serves_a_lambda_fitted_bundle_as_method(tmp_path):
    """models/default/model.onnx stays v1 until it is re-exported: with a signed bundle whose tables
    were fitted on λ, the runtime's η (and the swap's smoke test) is method.py's."""
    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey, TrustedKeys
    from a4d_edge.runtime.active import Active
    from a4d_edge.runtime.swap import smoke_test
    from helpers.runtime import save_pub

    eng = InferenceEngine(DEFAULT / "model.onnx", threads=1)
    assert eng.info.clips_lambda
    shipped = B.verify(B.read(DEFAULT / "bundle.a4db"), TrustedKeys.load([DEFAULT / "demo_key.pub"]))
    images = smooth_images(64, eng.size, seed=8)
    lam = eng.run(images, Head(shipped.axes, shipped.tables), 0.1)["lambda"]
    tables = _default_tables(shipped.axes, lam[:32])
    assert tables.x.min() < 0 or tables.x.max() > 1, "the case v1's clip gets wrong"
    key = SigningKey.generate()
    files = B.build(shipped.axes, tables, prompts=None, encoder_fingerprint=eng.info.fingerprint,
                    version=shipped.version + 1, key=key, tau_default=0.1, calibration={"method": "isotonic",
                                                                                      "fit_on": "lambda"})
    got = B.verify(B.read(B.write(files, tmp_path / "lam.a4db")), TrustedKeys.load([save_pub(key, tmp_path / "k.pub")]),
                   expect_fingerprint=eng.info.fingerprint)
    head = Head(got.axes, got.tables, got.version, got.bundle_id)
    out = eng.run(images[32:], head, 0.1)
    assert_served_as_method(out, head, 0.1)
    outside = (out["lambda"] < tables.x.min(axis=1)) | (out["lambda"] > 1)
    assert outside.any()
    assert np.any(raw_prob(DEFAULT / "model.onnx", images[32:], head, 0.1) != out["prob"])
    smoke_test(Active(engine=eng, head=head, names=head.names, tau=0.1, bundle_id=head.bundle_id,
                      version=head.version, kind="axis", fingerprint=eng.info.fingerprint), images[32:])
