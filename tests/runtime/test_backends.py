"""Every inference backend present gives the numpy reference's decisions on the same crops.

OpenVINO is the optional extra ``a4d-edge[openvino]``; its tests skip, with that reason,
where it is not installed. The reference is ``a4d_edge.method`` applied to the toy
encoder computed in numpy (``export.toy.toy_features``), not to any graph's output.
"""

import subprocess
import sys

import numpy as np
import pytest

from a4d_edge import method as m
from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.preprocess import PreprocessCfg, normalize
from a4d_edge.runtime import backend_openvino
from a4d_edge.runtime.engine import BACKENDS, Head, InferenceEngine
from helpers.toy import DIM, SEED, SIZE, toy_head

pytest.importorskip("onnx")  # the numpy toy encoder lives in export/toy.py, which builds graphs with onnx
from a4d_edge.export.toy import toy_features

NO_OPENVINO = "the openvino extra is not installed here (pip install 'a4d-edge[openvino]')"
needs_openvino = pytest.mark.skipif(not backend_openvino.available(), reason=NO_OPENVINO)
PRESENT = [pytest.param("onnxruntime"), pytest.param("openvino", marks=needs_openvino)]
CFG = PreprocessCfg(size=SIZE, interpolation="bilinear", resize_mode="squash")


def crops(n=48, seed=3):
    rng = np.random.default_rng(seed)
    # smooth random colour fields: the toy encoder pools 8×8 blocks, noise alone would average out
    base = rng.integers(0, 256, (n, 4, 4, 3)).astype(np.uint8)
    return np.ascontiguousarray(base.repeat(SIZE // 4, axis=1).repeat(SIZE // 4, axis=2))


def reference(images, axes, tables, tau):
    return m.predict(toy_features(normalize(images, CFG), DIM, SEED), axes, tables, tau)


def assert_same_decisions(out, ref):
    np.testing.assert_array_equal(out["label"], ref.label)
    np.testing.assert_array_equal(out["uncertain"], ref.uncertain)
    np.testing.assert_allclose(out["lambda"], ref.lam, atol=1e-4)
    np.testing.assert_allclose(out["prob"], ref.prob, atol=1e-3)


@pytest.mark.parametrize("backend", PRESENT)
def test_backend_decisions_equal_the_numpy_reference(toy_graph, backend):
    eng = InferenceEngine(toy_graph, threads=1, backend=backend)
    axes, tables = toy_head()
    images = crops()
    ref = reference(images, axes, tables, 0.1)
    assert 0 < ref.label.mean() < 1, "the crops must give both decisions"
    assert_same_decisions(eng.run(images, None, 0.1), ref)  # the built-in head
    assert_same_decisions(eng.run(images, Head(axes, tables), 0.1), ref)  # the same head, fed


@pytest.mark.parametrize("backend", PRESENT)
def test_head_and_k_change_between_runs_without_a_rebuild(toy_graph, backend):
    eng = InferenceEngine(toy_graph, threads=1, backend=backend)
    run = eng._run  # the compiled model stays the same object across every head below
    images = crops(16, seed=5)
    axes, tables = toy_head()
    rng = np.random.default_rng(11)
    other = m.AxisSet.from_text_embeddings(["a", "b", "c"], rng.normal(size=(3, DIM)), rng.normal(size=(3, DIM)))
    other_tables = m.CalibrationTables.from_knots([(np.array([0.2, 0.5, 0.9]), np.array([0.1, 0.4, 0.95]))] * 3)
    for head_axes, head_tables, tau in [(axes.select(axes.names[:5]), m.CalibrationTables(tables.x[:5], tables.y[:5]),
                                         0.1), (other, other_tables, 0.3), (axes, tables, 0.2)]:
        out = eng.run(images, Head(head_axes, head_tables), tau)
        assert out["lambda"].shape == (16, head_axes.k)
        assert_same_decisions(out, reference(images, head_axes, head_tables, tau))
    assert eng._run is run


@pytest.mark.parametrize("backend", PRESENT)
def test_one_engine_serves_concurrent_callers(toy_graph, backend):
    """The runtime runs one worker thread per camera on one engine (one OpenVINO infer request shared
    between threads corrupted the heap here: each thread gets its own)."""
    from concurrent.futures import ThreadPoolExecutor

    eng = InferenceEngine(toy_graph, threads=1, backend=backend)
    axes, tables = toy_head()
    batches = [crops(8, seed=s) for s in range(6)]
    refs = [reference(b, axes, tables, 0.1) for b in batches]
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda b: [eng.run(b, None, 0.1) for _ in range(20)], batches))
    for runs, ref in zip(outs, refs, strict=True):
        for out in runs:
            assert_same_decisions(out, ref)


@needs_openvino
def test_openvino_copy_feeds_the_head_as_inputs(toy_graph):
    """OpenVINO folds initializers that are also inputs: the copy it compiles has none of them."""
    import onnx

    parts = backend_openvino.split_fused(onnx.load(toy_graph))
    head = onnx.load_from_string(parts.head)
    inputs = {i.name for i in head.graph.input}
    assert set(backend_openvino.FEEDABLE) <= inputs
    assert not set(backend_openvino.FEEDABLE) & {t.name for t in head.graph.initializer}
    axes, _ = toy_head()
    np.testing.assert_array_equal(parts.builtin["axis_pos"], axes.axis_pos)  # the built-in head, kept beside
    enc = onnx.load_from_string(parts.encoder)
    assert [i.name for i in enc.graph.input] == ["image"] and [o.name for o in enc.graph.output] == [parts.features]


@needs_openvino
def test_openvino_bf16_keeps_every_decision_that_is_not_a_close_call(toy_graph):
    """bf16 (a graph whose a4d.precision says so) moves λ a little; only close calls may flip."""
    import onnx

    if not backend_openvino.cpu_has_bf16():
        pytest.skip("this CPU has no native bf16")
    model = onnx.load(toy_graph)
    next(p for p in model.metadata_props if p.key == "a4d.precision").value = "bf16"
    eng = InferenceEngine(model.SerializeToString(), threads=1, backend="openvino")
    axes, tables = toy_head()
    images = crops(64, seed=9)
    out, ref = eng.run(images, None, 0.1), reference(images, axes, tables, 0.1)
    clear = np.abs(ref.lam - 0.5) > 0.02
    np.testing.assert_array_equal(out["label"][clear], ref.label[clear])
    drift = np.abs(out["lambda"] - ref.lam).max()
    assert 1e-5 < drift < 0.02, f"λ drift {drift}: not bf16 (0) or more than bf16 (≥ 0.02)"


def test_unknown_backend_is_refused(toy_graph):
    with pytest.raises(UserInputError, match="backend"):
        InferenceEngine(toy_graph, backend="tensorrt")
    assert BACKENDS == ("onnxruntime", "openvino")


def test_runtime_config_backend_key():
    from a4d_edge.config import load_config
    from a4d_edge.runtime.config import RuntimeConfig

    assert load_config(RuntimeConfig, None).backend == "onnxruntime"
    assert load_config(RuntimeConfig, None, ["backend=openvino"]).backend == "openvino"
    with pytest.raises(ConfigError, match="backend"):
        load_config(RuntimeConfig, None, ["backend=tensorrt"])


def test_openvino_is_imported_only_when_chosen(toy_graph):
    code = ("import sys; import a4d_edge.runtime.engine as e, a4d_edge.runtime.backend_openvino; "
            f"e.InferenceEngine({str(toy_graph)!r}); "
            "assert not [k for k in sys.modules if k.split('.')[0] in ('openvino', 'onnx', 'nncf')], 'imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("backend", PRESENT)
def test_the_runtime_and_its_model_swaps_run_on_the_configured_backend(toy_graph, tmp_path, backend):
    """``backend`` reaches the engine the runtime starts with and the one a model bundle gets."""
    from a4d_edge.config import load_config
    from a4d_edge.runtime.config import RuntimeConfig
    from a4d_edge.runtime.node import RuntimeNode

    cfg = load_config(RuntimeConfig, None,
                      [f'model="{toy_graph}"', f'state_dir="{tmp_path / "state"}"', f'backend="{backend}"'])
    node = RuntimeNode(cfg)  # no Zenoh session until start()
    try:
        assert node.slot.active.engine.backend == backend
        assert node.bundles.backend == backend
        axes, tables = toy_head()
        ref = reference(crops(), axes, tables, 0.1)
        assert_same_decisions(node.slot.active.engine.run(crops(), Head(axes, tables), 0.1), ref)
    finally:
        node.close()


@pytest.mark.parametrize("backend", PRESENT)
def test_eval_loads_the_graph_on_the_chosen_backend(toy_graph, backend):
    from a4d_edge.commands.cliutil import load_engine

    assert load_engine(toy_graph, threads=1, backend=backend).backend == backend
    with pytest.raises(UserInputError, match="backend"):
        load_engine(toy_graph, backend="tensorrt")
