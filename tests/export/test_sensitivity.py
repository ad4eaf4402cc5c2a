"""int8 candidates for transformer-like encoders: the per-block scan finds a damaged block, the
mixed graph keeps it float, every int8 kind goes through the same gate, and what is chosen
decides as the numpy reference does on the same crops."""

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime.quantization")
from onnx import TensorProto, helper, numpy_helper

from a4d_edge import method as m
from a4d_edge.export import candidates as cand
from a4d_edge.export import sensitivity as sens
from a4d_edge.export.graph import build_fused, onnx_fingerprint
from a4d_edge.export.quantize import quantize_encoder_dynamic
from a4d_edge.export.verify import verify_against
from a4d_edge.preprocess import PreprocessCfg, normalize
from a4d_edge.runtime.engine import Head, InferenceEngine

pytestmark = pytest.mark.torch  # the full environment (onnx, the quantiser); no torch is imported

SIZE, GRID, WIDTH, BLOCKS, DAMAGED = 32, 4, 32, 3, 1
CFG = PreprocessCfg(size=SIZE, interpolation="bilinear", resize_mode="squash")


def block_weights(seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Three residual MLP blocks. Block 1 reads feature 0, which block 0 always zeroes, with weights
    1000× the others: harmless in float, ruinous for int8, whose one scale per tensor (or per output
    column) that row then sets."""
    rng = np.random.default_rng(seed)
    ws = []
    for i in range(BLOCKS):
        w = rng.normal(scale=0.3, size=(WIDTH, WIDTH)).astype(np.float32)
        b = rng.normal(scale=0.05, size=WIDTH).astype(np.float32)
        if i == 0:
            w[:, 0], b[0] = 0.0, -1.0  # feature 0 is relu(-1) = 0 whatever comes in
        if i == DAMAGED:
            w[0, :] = 300.0
        ws.append((w, b))
    return ws


def stem_weights(seed: int = 4) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(3 * GRID * GRID, WIDTH)).astype(np.float32)


def numpy_features(pixels: np.ndarray) -> np.ndarray:
    """The encoder below in float64 numpy: the reference that is not a graph."""
    n, c, s, _ = pixels.shape
    k = s // GRID
    x = pixels.reshape(n, c, GRID, k, GRID, k).mean(axis=(3, 5), dtype=np.float64).reshape(n, -1) @ stem_weights()
    x = np.maximum(x, 0.0)
    for i, (w, b) in enumerate(block_weights()):
        h = x @ w.astype(np.float64) + b
        x = np.maximum(h, 0.0) if i == 0 else x + np.maximum(h, 0.0)
    return x.astype(np.float32)


def block_encoder() -> onnx.ModelProto:
    k = SIZE // GRID
    nodes = [helper.make_node("AveragePool", ["pixels"], ["pooled"], kernel_shape=[k, k], strides=[k, k], name="pool"),
             helper.make_node("Flatten", ["pooled"], ["flat"], axis=1, name="flatten"),
             helper.make_node("MatMul", ["flat", "stem_w"], ["stem"], name="/stem/MatMul"),
             helper.make_node("Relu", ["stem"], ["x0"], name="/stem/Relu")]
    inits = [numpy_helper.from_array(stem_weights(), "stem_w")]
    x = "x0"
    for i, (w, b) in enumerate(block_weights()):
        p = f"/blocks.{i}"
        inits += [numpy_helper.from_array(w, f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
        nodes += [helper.make_node("MatMul", [x, f"w{i}"], [f"m{i}"], name=f"{p}/MatMul"),
                  helper.make_node("Add", [f"m{i}", f"b{i}"], [f"h{i}"], name=f"{p}/Add"),
                  helper.make_node("Relu", [f"h{i}"], [f"r{i}"], name=f"{p}/Relu")]
        if i == 0:
            x = f"r{i}"
        else:
            nodes.append(helper.make_node("Add", [x, f"r{i}"], [f"x{i + 1}"], name=f"{p}/Residual"))
            x = f"x{i + 1}"
    nodes.append(helper.make_node("Identity", [x], ["features"], name="out"))
    graph = helper.make_graph(nodes, "blocks", [helper.make_tensor_value_info("pixels", TensorProto.FLOAT,
                                                                             ["N", 3, SIZE, SIZE])],
                              [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", WIDTH])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(11)
    images = rng.integers(0, 256, (96, SIZE, SIZE, 3), dtype=np.uint8)
    calib, verify = images[:48], images[48:]
    z = numpy_features(normalize(images, CFG))
    # axes through the crops' own embeddings, so decisions are spread and not all near the threshold
    names = tuple(f"a{i}" for i in range(6))
    pick = rng.choice(len(z), 12, replace=False)
    axes = m.AxisSet.from_text_embeddings(names, z[pick[:6]], z[pick[6:]])
    tables = m.CalibrationTables.from_knots([(np.array([0.0, 0.5, 1.0]), np.array([0.02, 0.5, 0.98]))] * len(names))
    enc = block_encoder()

    def wrap(e, precision):
        return build_fused(e, CFG, axes, tables, fingerprint=onnx_fingerprint(enc), tau_default=0.1,
                           precision=precision).SerializeToString()

    return enc, wrap, Head(axes, tables), calib, verify


def test_the_encoder_graph_is_the_numpy_encoder(setup):
    enc, wrap, head, calib, verify = setup
    ref = m.predict(numpy_features(normalize(verify, CFG)), head.axes, head.tables, 0.1)
    p = verify_against(InferenceEngine(wrap(enc, "fp32"), threads=1), verify, ref, head, 0.1)
    assert p.decision_flips == 0 and p.max_abs_prob < 1e-4


def test_groups_and_quantising_only_or_all_but_named_nodes(setup):
    enc = setup[0]
    groups = sens.matmul_groups(enc)
    assert list(groups) == ["block 0", "block 1", "block 2", sens.OUTSIDE]
    assert groups["block 1"] == ["/blocks.1/MatMul"] and groups[sens.OUTSIDE] == ["/stem/MatMul"]

    def int8_matmuls(model):  # pre-processing may fuse a MatMul with its Add (a Gemm); int8 ones are MatMulInteger
        return sorted(n.name.split("/MatMulAddFusion")[0].removesuffix("_quant") for n in model.graph.node
                      if n.op_type == "MatMulInteger")

    assert int8_matmuls(quantize_encoder_dynamic(enc)) == sorted(n for ns in groups.values() for n in ns)
    assert int8_matmuls(quantize_encoder_dynamic(enc, only=("/blocks.1/MatMul",))) == ["/blocks.1/MatMul"]
    assert "/blocks.1/MatMul" not in int8_matmuls(quantize_encoder_dynamic(enc, exclude=("/blocks.1/MatMul",)))
    assert len(int8_matmuls(quantize_encoder_dynamic(enc, exclude=("/blocks.1/MatMul",)))) == 3


def test_the_scan_ranks_the_damaged_block_first_and_the_mixed_graph_keeps_it_float(setup):
    enc, wrap, head, calib, _ = setup
    score = sens.calib_score(wrap, wrap(enc, "fp32"), calib, head, 0.1, threads=1)
    rows = sens.scan(enc, score)
    assert rows[0].group == f"block {DAMAGED}" and rows[0].max_abs_prob > 0.05
    assert all(r.max_abs_prob < rows[0].max_abs_prob / 2 for r in rows[1:])
    graph, kept, p = sens.mixed(enc, score, rows, sens.matmul_groups(enc), 0.01, 0.05)
    assert kept[0] == f"block {DAMAGED}" and p.flip_rate <= 0.01 and p.max_abs_prob <= 0.05
    table = sens.format_sensitivity(rows)
    assert table.splitlines()[2].startswith("block 0") and f"block {DAMAGED}" in table


def test_every_int8_kind_is_gated_and_the_chosen_one_decides_as_the_numpy_reference(setup, tmp_path):
    enc, wrap, head, calib, verify = setup
    score = sens.calib_score(wrap, wrap(enc, "fp32"), calib, head, 0.1, threads=1)
    scanned: list = []
    graphs, notes = cand.build_graphs(enc, wrap, int8="auto", conv_share=0.0, calib_pixels=normalize(calib, CFG),
                                      backends=("onnxruntime",), score=score, limits=cand.Limits(),
                                      sensitivity_out=scanned)
    assert set(graphs) == {"fp32", "int8", "int8-pc", "int8-static", "int8-mixed"}, notes
    assert f"block {DAMAGED}" in notes["int8-mixed"] and len(scanned) == 4
    cands = cand.candidates(graphs, ("onnxruntime",), notes)
    ref = m.predict(numpy_features(normalize(verify, CFG)), head.axes, head.tables, 0.1)
    parity = {k: verify_against(e, verify, ref, head, 0.1) for k, e in cand.engines(cands, 1).items()}
    # every int8 graph is "faster", so only the gate decides
    timing = {c.name: {"median_ms": 10.0 if c.name == "fp32" else 5.0 - 0.1 * i} for i, c in enumerate(cands)}
    d = cand.choose(cands, parity, timing, cand.Limits())
    for damaged in ("int8", "int8-pc", "int8-static"):  # the damaged block in int8: refused
        assert any(ln.startswith(f"{damaged}:") and "fails the gate" in ln for ln in d.lines), d.lines
    assert d.chosen == "int8-mixed", d.lines
    chosen = InferenceEngine(graphs[d.chosen], threads=1).run(verify, head, 0.1)
    assert (chosen["label"] != ref.label).mean() <= 0.01
    assert np.abs(chosen["prob"] - ref.prob).max() <= 0.05


def test_the_float_graph_decides_as_the_numpy_reference_on_openvino_too(setup):
    # int8-mixed is an onnxruntime kernel (dynamic); on OpenVINO the graph that runs is the float one
    pytest.importorskip("openvino", reason="the openvino extra is not installed (pip install 'a4d-edge[openvino]')")
    enc, wrap, head, calib, verify = setup
    ref = m.predict(numpy_features(normalize(verify, CFG)), head.axes, head.tables, 0.1)
    e = InferenceEngine(wrap(enc, "fp32"), threads=1, backend="openvino")
    p = verify_against(e, verify, ref, head, 0.1)
    assert p.flip_rate <= 0.01 and p.max_abs_prob <= 0.05
