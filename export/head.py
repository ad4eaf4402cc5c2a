"""The A4D head as ONNX, written in onnxscript so that it reads like ``a4d_edge.method``.

One line here is one line of the numpy reference (``docs/design.md`` §2, §4): normalise,
project onto each axis, decide by λ > ½, calibrate the unclipped λ with the padded isotonic
tables (``method.calibrate``: clamp to the knot range, segment = number of inner knots below
λ, then linear interpolation, slope 0 on a zero-width segment), and flag η inside (τ, 1 − τ).
Contract ``a4d.fused/v2``; a v1 graph clipped λ to [0, 1] first (runtime/engine.py serves
both). :func:`head_nodes` turns the script into plain nodes with the contract's value names,
for :func:`export.graph.build_fused` to place behind the encoder. The parity tests hold it to ``method.predict``.

No ``from __future__ import annotations`` here: onnxscript reads the annotations as types.
"""

import onnx
from onnxscript import FLOAT, script
from onnxscript import opset17 as op

from a4d_edge import contract as C

INT64 = onnx.TensorProto.INT64


# tensor types with the graph's symbolic dimensions: N images, K axes, D features, M knots
Features = FLOAT["N", "D"]
Axes = FLOAT["K", "D"]
Knots = FLOAT["K", "M"]


@script(default_opset=op)
def a4d_head(z: Features, axis_pos: Axes, axis_neg: Axes, calib_x: Knots, calib_y: Knots, tau: FLOAT):
    # embedding = z / max(‖z‖, eps); similarities to both ends of each axis
    embedding = z / op.Max(op.Sqrt(op.ReduceSum(z * z, [1], keepdims=1)), 1e-12)
    sim_pos = op.MatMul(embedding, op.Transpose(axis_pos, perm=[1, 0]))
    sim_neg = op.MatMul(embedding, op.Transpose(axis_neg, perm=[1, 0]))
    # λ = (z·u − ⟨z_ā, u⟩) / ‖u‖², u = z_a − z_ā; the paper's decision is λ > ½
    u = axis_pos - axis_neg
    offset = op.ReduceSum(axis_neg * u, [1], keepdims=0)
    lam = (op.MatMul(embedding, op.Transpose(u, perm=[1, 0])) - offset) / op.ReduceSum(u * u, [1], keepdims=0)
    label = lam > 0.5
    # η = iso(λ) on the unclipped λ (contract a4d.fused/v2): λ clamped to each axis's knot range
    rc = op.Min(op.Max(lam, op.ReduceMin(calib_x, axes=[1], keepdims=0)), op.ReduceMax(calib_x, axes=[1], keepdims=0))
    # segment = #(inner knots x[:, 1:] < rc), as [N, K, 1]
    inner = calib_x[:, 1:]
    seg = op.ReduceSum(op.Cast(op.Less(op.Unsqueeze(inner, [0]), op.Unsqueeze(rc, [2])), to=INT64), [2], keepdims=1)
    # the segment's ends, gathered from the tables broadcast to [N, K, M]
    nkm = op.Concat(op.Shape(rc), op.Shape(calib_x, start=1), axis=0)
    xe = op.Expand(op.Unsqueeze(calib_x, [0]), nkm)
    ye = op.Expand(op.Unsqueeze(calib_y, [0]), nkm)
    x_lo = op.Squeeze(op.GatherElements(xe, seg, axis=2), [2])
    x_hi = op.Squeeze(op.GatherElements(xe, seg + 1, axis=2), [2])
    y_lo = op.Squeeze(op.GatherElements(ye, seg, axis=2), [2])
    y_hi = op.Squeeze(op.GatherElements(ye, seg + 1, axis=2), [2])
    # η = slope · (rc − x_lo) + y_lo, slope 0 on zero-width (padded) segments
    dx = x_hi - x_lo
    wide = dx > 0.0
    slope = op.Where(wide, (y_hi - y_lo) / op.Where(wide, dx, 1.0), 0.0)
    prob = slope * (rc - x_lo) + y_lo
    # uncertain ⇔ τ < η < 1 − τ
    uncertain = op.And(prob > tau, prob < 1.0 - tau)
    return embedding, sim_pos, sim_neg, lam, prob, label, uncertain


def head_nodes(features: str) -> list[onnx.NodeProto]:
    """The head's nodes reading the encoder's ``features``, writing the contract's outputs.

    The script's own inputs and outputs get the contract names (its ``lam`` is the graph's
    ``lambda``, a Python keyword); every other value and every node is put under ``a4d/``,
    apart from the encoder's ``enc/`` names.
    """
    graph = a4d_head.to_model_proto().graph
    rename = {graph.input[0].name: features, "tau": C.INPUT_TAU}
    rename.update({i.name: i.name for i in graph.input[1:] if i.name in C.HEAD_INPUTS})
    rename.update({o.name: name for o, name in zip(graph.output, C.OUTPUTS, strict=True)})

    def named(value: str) -> str:
        return rename.get(value) or ("a4d/" + value if value else value)

    nodes = []
    for node in graph.node:
        out = onnx.NodeProto()
        out.CopyFrom(node)
        out.input[:] = [named(v) for v in node.input]
        out.output[:] = [named(v) for v in node.output]
        first = out.output[0]
        out.name = first if first.startswith("a4d/") else "a4d/" + first
        nodes.append(out)
    return nodes
