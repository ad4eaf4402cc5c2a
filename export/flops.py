"""How far from the machine's limit: FLOPs per image, weight bytes per inference, GEMM peak.

FLOPs count the multiply-adds of Conv, ConvTranspose, MatMul and Gemm (2 per MAC; the
elementwise ops, softmax and norms are left out), with every shape read from one real run
of the graph at batch 1 (onnxruntime, no graph optimisation, the operands exposed as
outputs), so nothing depends on ONNX shape inference getting a TorchScript graph right.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

COMPUTE_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


def _op_flops(node: onnx.NodeProto, shape: Callable[[str], tuple[int, ...]]) -> float:
    op = node.op_type
    if op == "Conv":
        out, w = shape(node.output[0]), shape(node.input[1])
        return 2.0 * float(np.prod(out)) * float(np.prod(w[1:]))
    if op == "ConvTranspose":
        x, w = shape(node.input[0]), shape(node.input[1])
        return 2.0 * float(np.prod(x)) * float(np.prod(w[1:]))
    if op == "MatMul":
        a, out = shape(node.input[0]), shape(node.output[0])
        return 2.0 * float(np.prod(out)) * float(a[-1])
    if op == "Gemm":
        a, out = shape(node.input[0]), shape(node.output[0])
        trans_a = next((at.i for at in node.attribute if at.name == "transA"), 0)
        return 2.0 * float(np.prod(out)) * float(a[0] if trans_a else a[-1])
    return 0.0


def graph_flops(model: onnx.ModelProto, feeds: dict[str, np.ndarray]) -> dict[str, Any]:
    """FLOPs of one run with ``feeds`` (give batch 1 for per-image figures), by op type."""
    import onnxruntime as ort

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    inits = {t.name: tuple(int(d) for d in t.dims) for t in g.initializer}
    nodes = [n for n in g.node if n.op_type in COMPUTE_OPS]
    wanted = sorted({t for n in nodes for t in (*n.input[:2], n.output[0]) if t and t not in inits})
    have = {o.name for o in g.output}
    for t in wanted:
        if t not in have and t not in {i.name for i in g.input}:
            g.output.append(helper.make_empty_tensor_value_info(t))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    outs = dict(zip(names, sess.run(names, feeds), strict=True))
    shapes = {**inits, **{k: tuple(v.shape) for k, v in outs.items()}, **{k: tuple(v.shape) for k, v in feeds.items()}}
    by_op: dict[str, float] = dict.fromkeys(COMPUTE_OPS, 0.0)
    for n in nodes:
        by_op[n.op_type] += _op_flops(n, lambda t: shapes[t])
    total = float(sum(by_op.values()))
    return {"flops": total, "gflops": total / 1e9, "by_op": {k: v / 1e9 for k, v in by_op.items() if v},
            "conv_share": by_op["Conv"] / total if total else 0.0}


_ELEM_BYTES = {TensorProto.INT8: 1, TensorProto.UINT8: 1, TensorProto.INT4: 0.5, TensorProto.UINT4: 0.5}
_FLOATS = (TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.BFLOAT16)


def weight_bytes(model: onnx.ModelProto, float_bytes: float = 4.0, skip: tuple[str, ...] = ()) -> int:
    """Bytes of weights a run reads: int8 at 1 byte, float weights at ``float_bytes`` (4 where the
    kernels compute in fp32 — fp16-stored weights are cast up once at load — 2 in bf16).
    Scalars and shape tensors (int64) do not count."""
    total = 0.0
    for t in model.graph.initializer:
        if t.name in skip:
            continue
        n = float(np.prod(t.dims)) if t.dims else 1.0
        if n < 16:
            continue
        if t.data_type in _FLOATS:
            total += n * float_bytes
        elif t.data_type in _ELEM_BYTES:
            total += n * _ELEM_BYTES[t.data_type]
    return int(total)


def _best_ms(fn: Callable[[], Any], repeats: int, max_seconds: float) -> float:
    fn()
    best, t_end = float("inf"), time.monotonic() + max_seconds
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        if time.monotonic() > t_end:
            break
    return best * 1e3


def _gemm_graph(n: int, seed: int = 0) -> onnx.ModelProto:
    w = np.random.default_rng(seed).standard_normal((n, n)).astype(np.float32)
    g = helper.make_graph([helper.make_node("MatMul", ["a", "w"], ["c"])], "gemm",
                          [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
                          [numpy_helper.from_array(w, "w")])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def matmul_peak(threads: int, n: int = 1024, repeats: int = 10, max_seconds: float = 20.0,
                openvino: bool = False) -> dict[str, float]:
    """GFLOP/s of one n×n×n GEMM on this machine (best of ``repeats``): numpy fp32, onnxruntime fp32
    and int8 (dynamic quantised MatMul), and OpenVINO f32/bf16 if asked. The ceiling each backend's
    achieved GFLOP/s is read against."""
    import tempfile
    from pathlib import Path

    import onnxruntime as ort

    flops = 2.0 * n ** 3
    a = np.random.default_rng(1).standard_normal((n, n)).astype(np.float32)
    out: dict[str, float] = {"n": float(n), "threads": float(threads)}
    try:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=threads):
            b = a.T.copy()
            out["numpy_fp32"] = flops / _best_ms(lambda: a @ b, repeats, max_seconds) / 1e6
    except ImportError:  # no threadpoolctl: numpy's own thread count, said so
        b = a.T.copy()
        out["numpy_fp32_default_threads"] = flops / _best_ms(lambda: a @ b, repeats, max_seconds) / 1e6
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads, so.log_severity_level = threads, 1, 3
    model = _gemm_graph(n)
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    out["ort_fp32"] = flops / _best_ms(lambda: sess.run(None, {"a": a}), repeats, max_seconds) / 1e6
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp, "g.onnx"), Path(tmp, "g8.onnx")
        onnx.save(model, src)
        root.setLevel(logging.ERROR)  # the quantiser's advice to pre-process, on the root logger
        try:
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        finally:
            root.setLevel(level)
        s8 = ort.InferenceSession(str(dst), so, providers=["CPUExecutionProvider"])
        out["ort_int8_dynamic"] = flops / _best_ms(lambda: s8.run(None, {"a": a}), repeats, max_seconds) / 1e6
    if openvino:
        import openvino as ov

        from a4d_edge.runtime.backend_openvino import compile_config, cpu_has_bf16

        core = ov.Core()
        for prec in ("f32", "bf16") if cpu_has_bf16() else ("f32",):
            req = core.compile_model(core.read_model(model.SerializeToString()), "CPU",
                                     compile_config(threads, prec)).create_infer_request()
            out[f"openvino_{prec}"] = flops / _best_ms(partial(req.infer, {"a": a}), repeats, max_seconds) / 1e6
    return out
