"""The fused graph: uint8 image in, affordances out (docs/design.md §4).

The encoder comes from torch as an ONNX graph with a float NCHW input and an [N, D]
feature output; this module wraps it with preprocessing in front and the A4D head
behind. The head is ``export/head.py``, written in onnxscript line by line as
``a4d_edge.method``. Its parameters are initializers that are also graph inputs with
symbolic K and M: the graph runs on its built-in head, and a runtime can feed another
one on every run (a hot-swap without rebuilding the session).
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

from .head import head_nodes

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
        _const(TAU, tau_default),
        numpy_helper.from_array(axes.axis_pos.astype(np.float32), "axis_pos"),
        numpy_helper.from_array(axes.axis_neg.astype(np.float32), "axis_neg"),
        numpy_helper.from_array(tables.x.astype(np.float32), "calib_x"),
        numpy_helper.from_array(tables.y.astype(np.float32), "calib_y"),
    ]
    # uint8 NHWC → the encoder's float NCHW input: /255, −mean, /std, transpose
    pre = [
        helper.make_node("Cast", [IMAGE], ["a4d/img_f"], name="a4d/img_f", to=TensorProto.FLOAT),
        helper.make_node("Div", ["a4d/img_f", "a4d/c255"], ["a4d/img_01"], name="a4d/img_01"),
        helper.make_node("Sub", ["a4d/img_01", "a4d/mean"], ["a4d/img_c"], name="a4d/img_c"),
        helper.make_node("Div", ["a4d/img_c", "a4d/std"], ["a4d/img_n"], name="a4d/img_n"),
        helper.make_node("Transpose", ["a4d/img_n"], [enc_in], name="a4d/to_nchw", perm=[0, 3, 1, 2]),
    ]
    nodes = pre + list(g.node) + head_nodes(enc_out)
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
