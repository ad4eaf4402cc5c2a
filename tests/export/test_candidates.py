"""Backend × precision candidates: the choice, graph surgery, FLOP counting, `bench export --graph` (no torch)."""

import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper

from a4d_edge.export import candidates as cand
from a4d_edge.export.compact import expand_fp16, store_fp16
from a4d_edge.export.flops import graph_flops, weight_bytes
from a4d_edge.export.graph import build_fused, metadata, onnx_fingerprint
from a4d_edge.export.surgery import encoder_of, head_of, refuse, with_precision
from a4d_edge.export.toy import toy_encoder
from a4d_edge.export.verify import ParityReport
from a4d_edge.preprocess import PreprocessCfg
from a4d_edge.runtime.engine import InferenceEngine
from helpers.toy import toy_head

pytestmark = pytest.mark.torch  # the full environment (onnx); no torch is imported


def parity(flips=0, drift=0.0, n=100, k=10):
    return ParityReport(n_images=n, k=k, max_abs_embedding=0.0, max_abs_lambda=0.0, max_abs_prob=drift,
                        decision_flips=flips, uncertain_flips=0, min_decision_margin=0.1)


def c(name, backend="onnxruntime", graph=None):
    return cand.Candidate(name, backend, graph or name.split(":")[-1].replace("bf16", "fp32"), b"")


def ms(**kw):
    return {k.replace("__", ":").replace("_", "-"): {"median_ms": v} for k, v in kw.items()}


def test_choose_takes_the_fastest_within_the_gate():
    cands = [c("fp32"), c("int8"), c("int8-static"), c("openvino:fp32", "openvino"),
             c("openvino:bf16", "openvino")]
    par = {"fp32": parity(), "int8": parity(1, 0.01), "int8-static": parity(5, 0.2),
           "openvino:fp32": parity(), "openvino:bf16": parity(0, 0.02)}
    t = ms(fp32=10.0, int8=6.0, int8_static=2.0, openvino__fp32=9.8, openvino__bf16=5.0)
    d = cand.choose(cands, par, t, cand.Limits())
    assert d.chosen == "openvino:bf16" and d.backend == "openvino"
    assert 'backend = "openvino"' in d.why
    assert any("int8-static" in ln and "fails the gate" in ln for ln in d.lines)
    assert any(ln.startswith("openvino:fp32") and "not ≥ 1.05× faster" in ln for ln in d.lines)
    # forced: the fastest reduced candidate, gate or not
    assert cand.choose(cands, par, t, cand.Limits(), int8="force").chosen == "int8-static"


def test_an_openvino_graph_must_also_pass_on_onnxruntime():
    cands = [c("fp32"), c("int8-nncf"), c("openvino:int8-nncf", "openvino")]
    par = {"fp32": parity(), "int8-nncf": parity(3, 0.3), "openvino:int8-nncf": parity(0, 0.01)}
    d = cand.choose(cands, par, ms(fp32=10.0, int8_nncf=8.0, openvino__int8_nncf=3.0), cand.Limits())
    assert d.chosen == "fp32" and "no other candidate" in d.why
    assert any("fails the gate on onnxruntime" in ln for ln in d.lines)


def test_resolve_backends():
    assert cand.resolve_backends("auto")[0] == "onnxruntime"
    assert cand.resolve_backends(["openvino"] if "openvino" in cand.resolve_backends() else ["onnxruntime"])[0] \
        == "onnxruntime"  # the reference always runs on onnxruntime
    with pytest.raises(Exception, match="unknown backend"):
        cand.resolve_backends(["tensorrt"])


def test_encoder_cut_out_and_fused_again_is_the_same_graph(toy_graph):
    src = onnx.load(toy_graph)
    enc = encoder_of(src)
    assert [i.name for i in enc.graph.input] == ["pixels"] and [o.name for o in enc.graph.output] == ["features"]
    again = refuse(src, enc, "fp32")
    assert metadata(again) == metadata(src)
    axes, tables, tau = head_of(src)
    ta, tt = toy_head()
    np.testing.assert_array_equal(axes.axis_pos, ta.axis_pos)
    np.testing.assert_array_equal(tables.x, tt.x)
    assert tau == pytest.approx(0.1)
    images = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    a, b = InferenceEngine(toy_graph).run(images), InferenceEngine(again.SerializeToString()).run(images)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    bf = InferenceEngine(with_precision(src, "bf16"))
    assert bf.info.precision == "bf16" and InferenceEngine(toy_graph).info.precision == "fp32"


def test_fp16_storage_round_trip():
    enc = toy_encoder(32, 16, seed=1)
    w = numpy_helper.to_array(next(t for t in enc.graph.initializer if t.name == "proj_w"))
    enc.graph.initializer.remove(next(t for t in enc.graph.initializer if t.name == "proj_w"))
    enc.graph.initializer.append(numpy_helper.from_array(w.astype(np.float16).astype(np.float32), "proj_w"))
    stored = store_fp16(enc, min_elements=16)
    assert any(n.op_type == "Cast" for n in stored.graph.node)
    back = expand_fp16(stored)
    assert not any(n.op_type == "Cast" for n in back.graph.node)
    assert weight_bytes(stored) == weight_bytes(back) == 48 * 16 * 4 + 16 * 4  # cast up once: read as fp32
    assert weight_bytes(back, float_bytes=2.0) == 48 * 16 * 2 + 16 * 2


def conv_encoder(size=16, cout=8, dim=4):
    rng = np.random.default_rng(0)
    nodes = [helper.make_node("Conv", ["pixels", "w"], ["c"], pads=[1, 1, 1, 1], name="conv"),
             helper.make_node("GlobalAveragePool", ["c"], ["p"]),
             helper.make_node("Flatten", ["p"], ["f"]),
             helper.make_node("MatMul", ["f", "proj"], ["features"])]
    pixels = helper.make_tensor_value_info("pixels", TensorProto.FLOAT, ["N", 3, size, size])
    g = helper.make_graph(nodes, "conv", [pixels],
                          [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", dim])],
                          [numpy_helper.from_array(rng.normal(size=(cout, 3, 3, 3)).astype(np.float32), "w"),
                           numpy_helper.from_array(rng.normal(size=(cout, dim)).astype(np.float32), "proj")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_flops_are_read_from_a_real_run():
    enc = conv_encoder()
    r = graph_flops(enc, {"pixels": np.zeros((1, 3, 16, 16), np.float32)})
    conv, mm = 2 * 8 * 16 * 16 * 3 * 3 * 3, 2 * 8 * 4
    assert r["flops"] == conv + mm and r["by_op"]["Conv"] * 1e9 == pytest.approx(conv)
    assert r["conv_share"] == pytest.approx(conv / (conv + mm))
    axes, tables = toy_head(names=("a", "b", "c"), dim=4)
    fused = build_fused(enc, PreprocessCfg(size=16), axes, tables, fingerprint=onnx_fingerprint(enc))
    f = graph_flops(fused, {"image": np.zeros((1, 16, 16, 3), np.uint8)})
    assert f["flops"] == conv + mm + 3 * (2 * 3 * 4)  # + the head's three [1,4]×[4,3] MatMuls


def test_bench_export_on_a_graph(toy_graph, tmp_path, capsys):
    from a4d_edge.cli import main

    js, png = tmp_path / "b.json", tmp_path / "b.png"
    assert main(["bench", "export", "--graph", str(toy_graph), "--repeats", "2", "--batches", "1", "2",
                 "--verify-images", "8", "--no-peak", "--json", str(js), "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "GFLOPs per image" in out and "chosen:" in out and "int8-static: not built" in out
    rep = json.loads(js.read_text())
    names = {r["backend"] for r in rep["rows"]}
    assert {"fp32", "int8"} <= names and {r["batch"] for r in rep["rows"]} == {1, 2}
    assert rep["parity"]["fp32"]["decision_flips"] == 0 and rep["gflops_per_image"] > 0
    assert all(r["achieved_gflops_s"] > 0 and r["weight_bytes"] > 0 for r in rep["rows"])
    assert png.stat().st_size > 1000


def test_cpu_clock_counts_work_not_sleep():
    """The CPU clock is the whole process's: measured in a fresh one, without other tests' threads.

    In the test process, thread pools left by earlier tests (onnxruntime's spinning
    intra-op pool, a Zenoh runtime) burn CPU during the sleep and are counted too; CI
    saw a 20 ms sleep take 20 ms of process CPU that way.
    """
    import subprocess
    import sys

    from a4d_edge.export.timing import interleaved

    code = (
        "import json, time\n"
        "import numpy as np\n"
        "from a4d_edge.export.timing import interleaved\n"
        "def work():\n"
        "    x = np.ones(20000)\n"
        "    for _ in range(20):\n"
        "        x = np.sqrt(x + 1.0)\n"
        "fns = {'sleep': lambda: time.sleep(0.02), 'work': work}\n"
        "cpu = interleaved(fns, warmup=1, repeats=3, block=3, settle_s=0.0, clock='cpu')\n"
        "wall = interleaved(fns, warmup=1, repeats=3, block=3, settle_s=0.0)\n"
        "print(json.dumps({'cpu': cpu, 'wall': wall}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    cpu, wall = figures["cpu"], figures["wall"]
    assert wall["sleep"]["median_ms"] >= 20.0 and cpu["sleep"]["median_ms"] < 5.0, figures  # asleep: no CPU
    assert cpu["work"]["median_ms"] > 0

    def work():
        pass

    with pytest.raises(ValueError, match="clock"):
        interleaved({"x": work}, clock="gpu")
