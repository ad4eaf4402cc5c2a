"""Take a fused graph apart and put it back: its encoder, its built-in head, a new precision.

``a4d-edge bench export --graph`` and the int8 work on a shipped graph use this when no
torch checkpoint is at hand (the default model ships as a graph only): the encoder is cut
out (``pixels`` → ``features``), quantised, and fused again with the same head and
metadata by :func:`export.graph.build_fused`, so the result is the same contract.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from a4d_edge import contract as C
from a4d_edge.contract import HEAD_INPUTS
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.runtime.backend_openvino import encoder_output, slice_graph
from a4d_edge.runtime.engine import GraphInfo

from .compact import expand_fp16
from .graph import build_fused, metadata

ENC_PREFIX = "enc/"


def encoder_input(model: onnx.ModelProto) -> str:
    """The encoder's float NCHW input: what the preprocessing's Transpose writes."""
    for n in model.graph.node:
        if n.op_type == "Transpose" and n.input and n.input[0] == "a4d/img_n":
            return str(n.output[0])
    raise ValueError("not an a4d fused graph: no preprocessing Transpose")


def encoder_of(model: onnx.ModelProto) -> onnx.ModelProto:
    """The fused graph's encoder as a graph of its own, fp16-stored weights back to float32."""
    info = GraphInfo.from_metadata(metadata(model), "graph")
    s, d = int(info.preprocess.size), int(info.embedding_dim)
    enc_in, enc_out = encoder_input(model), encoder_output(model)
    enc = slice_graph(model, [helper.make_tensor_value_info(enc_in, TensorProto.FLOAT, ["N", 3, s, s])],
                      [helper.make_tensor_value_info(enc_out, TensorProto.FLOAT, ["N", d])], "encoder")
    del enc.metadata_props[:]
    for node in enc.graph.node:
        if node.name.startswith(ENC_PREFIX):
            node.name = node.name[len(ENC_PREFIX):]
    return expand_fp16(enc)


def head_of(model: onnx.ModelProto) -> tuple[AxisSet, CalibrationTables, float]:
    """The built-in head: axes, tables and τ default, from the initializers and metadata."""
    info = GraphInfo.from_metadata(metadata(model), "graph")
    a = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer if t.name in HEAD_INPUTS}
    axes = AxisSet(tuple(info.affordances), np.array(a["axis_pos"]), np.array(a["axis_neg"]))
    return axes, CalibrationTables(np.array(a["calib_x"]), np.array(a["calib_y"])), info.tau_default


def refuse(model: onnx.ModelProto, encoder: onnx.ModelProto, precision: str) -> onnx.ModelProto:
    """``encoder`` in place of the fused graph's own, same head, same metadata, new precision."""
    meta = metadata(model)
    info = GraphInfo.from_metadata(meta, "graph")
    axes, tables, tau = head_of(model)
    return build_fused(encoder, info.preprocess, axes, tables, fingerprint=info.fingerprint, tau_default=tau,
                       bundle_version=info.bundle_version, bundle_id=info.bundle_id, precision=precision)


def with_precision(model: onnx.ModelProto | bytes, precision: str) -> bytes:
    """The same graph with another ``a4d.precision`` (``bf16`` asks OpenVINO for bf16)."""
    m = onnx.ModelProto()
    if isinstance(model, (bytes, bytearray)):
        m.ParseFromString(bytes(model))
    else:
        m.CopyFrom(model)
    for p in m.metadata_props:
        if p.key == C.META_PRECISION:
            p.value = precision
            break
    else:
        p = m.metadata_props.add()
        p.key, p.value = C.META_PRECISION, precision
    out: bytes = m.SerializeToString()
    return out
