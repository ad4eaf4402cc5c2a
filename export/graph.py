"""The fused graph: uint8 image in, affordances out (docs/design.md §4).

The encoder comes from torch as an ONNX graph with a float NCHW input and an [N, D]
feature output; this module wraps it with preprocessing in front and the A4D head
behind, written op by op with ``onnx.helper`` so its arithmetic follows
``a4d_edge.method`` exactly. The head parameters are initializers that are also graph
inputs with symbolic K and M: the graph runs on its built-in head, and a runtime can
feed another one on every run (a hot-swap without rebuilding the session).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from a4d_edge import contract as C
from a4d_edge.contract import HEAD_INPUTS, OUTPUTS
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.preprocess import PreprocessCfg

__all__ = ["HEAD_INPUTS", "OUTPUTS", "IMAGE", "TAU", "OPSET", "build_fused", "metadata", "onnx_fingerprint"]

IMAGE, TAU = C.INPUT_IMAGE, C.INPUT_TAU
OPSET = 17


def onnx_fingerprint(model: onnx.ModelProto) -> str:
    """sha256 over an ONNX encoder's initializers (names and raw bytes), sorted."""
    h = hashlib.sha256()
    for init in sorted(model.graph.initializer, key=lambda t: t.name):
        h.update(init.name.encode())
        h.update(numpy_helper.to_array(init).tobytes())
    return h.hexdigest()


def _const(name: str, value, dtype=np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def build_fused(
    encoder: onnx.ModelProto,
    preprocess: PreprocessCfg,
    axes: AxisSet,
    tables: CalibrationTables,
    *,
    fingerprint: str,
    tau_default: float = 0.1,
    bundle_version: int = 0,
    bundle_id: str = "",
    precision: str = "fp32",
) -> onnx.ModelProto:
    """Wrap ``encoder`` (one float input ``[N,3,S,S]``, one output ``[N,D]``)."""
    enc = onnx.ModelProto()
    enc.CopyFrom(encoder)
    g = enc.graph
    if len(g.input) - len([i for i in g.input if i.name in {t.name for t in g.initializer}]) != 1 or len(g.output) != 1:
        raise ValueError("the encoder graph must have exactly one data input and one output")
    enc_in = next(i.name for i in g.input if i.name not in {t.name for t in g.initializer})
    enc_out = g.output[0].name
    for node in g.node:
        if node.name:
            node.name = "enc/" + node.name
    # the encoder's own input is now fed by the preprocessing nodes
    kept_inputs = [i for i in g.input if i.name != enc_in]
    del g.input[:]
    g.input.extend(kept_inputs)
    del g.output[:]

    s = int(preprocess.size)
    n, k, m, d = "N", "K", "M", axes.dim
    inits = [
        _const("a4d/c255", 255.0),
        _const("a4d/mean", np.asarray(preprocess.mean, np.float32).reshape(1, 1, 1, 3)),
        _const("a4d/std", np.asarray(preprocess.std, np.float32).reshape(1, 1, 1, 3)),
        _const("a4d/eps", 1e-12),
        _const("a4d/zero", 0.0),
        _const("a4d/one", 1.0),
        _const("a4d/half", 0.5),
        _const("a4d/ax1", [1], np.int64),
        _const("a4d/ax2", [2], np.int64),
        _const("a4d/ax0", [0], np.int64),
        _const("a4d/i1", [1], np.int64),
        _const("a4d/imax", [np.iinfo(np.int64).max], np.int64),
        _const("a4d/i1s", 1, np.int64),
        _const(TAU, tau_default),
        numpy_helper.from_array(axes.axis_pos.astype(np.float32), "axis_pos"),
        numpy_helper.from_array(axes.axis_neg.astype(np.float32), "axis_neg"),
        numpy_helper.from_array(tables.x.astype(np.float32), "calib_x"),
        numpy_helper.from_array(tables.y.astype(np.float32), "calib_y"),
    ]
    def N(op, ins, outs, **kw):  # noqa: N802 - one capital letter keeps the node listing below readable
        return helper.make_node(op, ins, outs, name=outs[0] if outs[0].startswith("a4d/") else "a4d/" + outs[0], **kw)
    pre = [
        N("Cast", [IMAGE], ["a4d/img_f"], to=TensorProto.FLOAT),
        N("Div", ["a4d/img_f", "a4d/c255"], ["a4d/img_01"]),
        N("Sub", ["a4d/img_01", "a4d/mean"], ["a4d/img_c"]),
        N("Div", ["a4d/img_c", "a4d/std"], ["a4d/img_n"]),
        N("Transpose", ["a4d/img_n"], [enc_in], perm=[0, 3, 1, 2]),
    ]
    head = [
        # embedding = z / max(‖z‖, eps)
        N("Mul", [enc_out, enc_out], ["a4d/z2"]),
        N("ReduceSum", ["a4d/z2", "a4d/ax1"], ["a4d/z2s"], keepdims=1),
        N("Sqrt", ["a4d/z2s"], ["a4d/znorm"]),
        N("Max", ["a4d/znorm", "a4d/eps"], ["a4d/znorm_c"]),
        N("Div", [enc_out, "a4d/znorm_c"], ["embedding"]),
        # similarities
        N("Transpose", ["axis_pos"], ["a4d/pos_t"], perm=[1, 0]),
        N("Transpose", ["axis_neg"], ["a4d/neg_t"], perm=[1, 0]),
        N("MatMul", ["embedding", "a4d/pos_t"], ["sim_pos"]),
        N("MatMul", ["embedding", "a4d/neg_t"], ["sim_neg"]),
        # λ = (z·u − ⟨z_ā, u⟩) / ‖u‖²
        N("Sub", ["axis_pos", "axis_neg"], ["a4d/u"]),
        N("Mul", ["a4d/u", "a4d/u"], ["a4d/uu_e"]),
        N("ReduceSum", ["a4d/uu_e", "a4d/ax1"], ["a4d/uu"], keepdims=0),
        N("Mul", ["axis_neg", "a4d/u"], ["a4d/off_e"]),
        N("ReduceSum", ["a4d/off_e", "a4d/ax1"], ["a4d/off"], keepdims=0),
        N("Transpose", ["a4d/u"], ["a4d/u_t"], perm=[1, 0]),
        N("MatMul", ["embedding", "a4d/u_t"], ["a4d/zu"]),
        N("Sub", ["a4d/zu", "a4d/off"], ["a4d/zu_off"]),
        N("Div", ["a4d/zu_off", "a4d/uu"], ["lambda"]),
        N("Greater", ["lambda", "a4d/half"], ["label"]),
        # r = clip(λ, 0, 1), then clip to each axis's knot range
        N("Clip", ["lambda", "a4d/zero", "a4d/one"], ["a4d/r"]),
        N("ReduceMin", ["calib_x"], ["a4d/x_lo_all"], axes=[1], keepdims=0),
        N("ReduceMax", ["calib_x"], ["a4d/x_hi_all"], axes=[1], keepdims=0),
        N("Max", ["a4d/r", "a4d/x_lo_all"], ["a4d/r_lo"]),
        N("Min", ["a4d/r_lo", "a4d/x_hi_all"], ["a4d/rc"]),
        # segment = #(inner knots x[:, 1:] < rc)
        N("Slice", ["calib_x", "a4d/i1", "a4d/imax", "a4d/ax1"], ["a4d/x_inner"]),
        N("Unsqueeze", ["a4d/x_inner", "a4d/ax0"], ["a4d/x_inner3"]),
        N("Unsqueeze", ["a4d/rc", "a4d/ax2"], ["a4d/rc3"]),
        N("Less", ["a4d/x_inner3", "a4d/rc3"], ["a4d/below"]),
        N("Cast", ["a4d/below"], ["a4d/below_i"], to=TensorProto.INT64),
        N("ReduceSum", ["a4d/below_i", "a4d/ax2"], ["a4d/seg"], keepdims=1),
        N("Add", ["a4d/seg", "a4d/i1s"], ["a4d/seg1"]),
        # gather the segment's ends from the tables broadcast to [N, K, M]
        N("Shape", ["a4d/rc3"], ["a4d/shape_nk1"]),
        N("Shape", ["calib_x"], ["a4d/shape_km"]),
        N("Slice", ["a4d/shape_nk1", "a4d/ax0", "a4d/ax2", "a4d/ax0"], ["a4d/shape_nk"]),
        N("Slice", ["a4d/shape_km", "a4d/i1", "a4d/ax2", "a4d/ax0"], ["a4d/shape_m"]),
        N("Concat", ["a4d/shape_nk", "a4d/shape_m"], ["a4d/shape_nkm"], axis=0),
        N("Unsqueeze", ["calib_x", "a4d/ax0"], ["a4d/x3"]),
        N("Unsqueeze", ["calib_y", "a4d/ax0"], ["a4d/y3"]),
        N("Expand", ["a4d/x3", "a4d/shape_nkm"], ["a4d/xe"]),
        N("Expand", ["a4d/y3", "a4d/shape_nkm"], ["a4d/ye"]),
        N("GatherElements", ["a4d/xe", "a4d/seg"], ["a4d/x_lo3"], axis=2),
        N("GatherElements", ["a4d/xe", "a4d/seg1"], ["a4d/x_hi3"], axis=2),
        N("GatherElements", ["a4d/ye", "a4d/seg"], ["a4d/y_lo3"], axis=2),
        N("GatherElements", ["a4d/ye", "a4d/seg1"], ["a4d/y_hi3"], axis=2),
        N("Squeeze", ["a4d/x_lo3", "a4d/ax2"], ["a4d/x_lo"]),
        N("Squeeze", ["a4d/x_hi3", "a4d/ax2"], ["a4d/x_hi"]),
        N("Squeeze", ["a4d/y_lo3", "a4d/ax2"], ["a4d/y_lo"]),
        N("Squeeze", ["a4d/y_hi3", "a4d/ax2"], ["a4d/y_hi"]),
        # η = slope · (rc − x_lo) + y_lo, slope 0 on zero-width (padded) segments
        N("Sub", ["a4d/x_hi", "a4d/x_lo"], ["a4d/dx"]),
        N("Sub", ["a4d/y_hi", "a4d/y_lo"], ["a4d/dy"]),
        N("Greater", ["a4d/dx", "a4d/zero"], ["a4d/dx_pos"]),
        N("Where", ["a4d/dx_pos", "a4d/dx", "a4d/one"], ["a4d/dx_safe"]),
        N("Div", ["a4d/dy", "a4d/dx_safe"], ["a4d/slope_raw"]),
        N("Where", ["a4d/dx_pos", "a4d/slope_raw", "a4d/zero"], ["a4d/slope"]),
        N("Sub", ["a4d/rc", "a4d/x_lo"], ["a4d/t"]),
        N("Mul", ["a4d/slope", "a4d/t"], ["a4d/st"]),
        N("Add", ["a4d/st", "a4d/y_lo"], ["prob"]),
        # uncertain ⇔ τ < η < 1 − τ
        N("Sub", ["a4d/one", TAU], ["a4d/one_m_tau"]),
        N("Greater", ["prob", TAU], ["a4d/above_tau"]),
        N("Less", ["prob", "a4d/one_m_tau"], ["a4d/below_1mtau"]),
        N("And", ["a4d/above_tau", "a4d/below_1mtau"], ["uncertain"]),
    ]
    nodes = pre + list(g.node) + head
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend(inits)
    fl = TensorProto.FLOAT
    new_inputs = [
        helper.make_tensor_value_info(IMAGE, TensorProto.UINT8, [n, s, s, 3]),
        helper.make_tensor_value_info(TAU, fl, []),
        helper.make_tensor_value_info("axis_pos", fl, [k, d]),
        helper.make_tensor_value_info("axis_neg", fl, [k, d]),
        helper.make_tensor_value_info("calib_x", fl, [k, m]),
        helper.make_tensor_value_info("calib_y", fl, [k, m]),
    ]
    all_inputs = new_inputs + list(g.input)
    del g.input[:]
    g.input.extend(all_inputs)
    g.output.extend([
        helper.make_tensor_value_info("embedding", fl, [n, d]),
        helper.make_tensor_value_info("sim_pos", fl, [n, k]),
        helper.make_tensor_value_info("sim_neg", fl, [n, k]),
        helper.make_tensor_value_info("lambda", fl, [n, k]),
        helper.make_tensor_value_info("prob", fl, [n, k]),
        helper.make_tensor_value_info("label", TensorProto.BOOL, [n, k]),
        helper.make_tensor_value_info("uncertain", TensorProto.BOOL, [n, k]),
    ])
    # drop stale shape annotations of the encoder's old input/output
    keep_vi = [v for v in g.value_info if v.name not in (enc_in,)]
    del g.value_info[:]
    g.value_info.extend(keep_vi)
    g.name = "a4d_fused"
    meta = {
        C.META_CONTRACT: C.GRAPH_CONTRACT,
        C.META_FINGERPRINT: fingerprint,
        C.META_PREPROCESS: json.dumps(preprocess.to_dict(), sort_keys=True),
        C.META_AFFORDANCES: json.dumps(list(axes.names)),
        C.META_BUNDLE_VERSION: str(int(bundle_version)),
        C.META_BUNDLE_ID: bundle_id,
        C.META_EMBEDDING_DIM: str(d),
        C.META_TAU_DEFAULT: repr(float(tau_default)),
        C.META_PRECISION: precision,
    }
    set_metadata(enc, meta)
    opset = max([o.version for o in enc.opset_import if o.domain in ("", "ai.onnx")] + [OPSET])
    for o in enc.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = opset
    enc.producer_name = "a4d-edge"
    onnx.checker.check_model(enc, full_check=False)
    return enc


def set_metadata(model: onnx.ModelProto, meta: dict[str, str]) -> None:
    existing = {p.key: p for p in model.metadata_props}
    for key, value in meta.items():
        if key in existing:
            existing[key].value = value
        else:
            p = model.metadata_props.add()
            p.key, p.value = key, value


def metadata(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}
