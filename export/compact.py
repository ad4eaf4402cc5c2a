"""Store an encoder's large weights as float16 while computing in float32.

Weights are first rounded to float16-representable values in torch (so the torch
reference, the fingerprint and the graph all see the same numbers), then stored as
float16 initializers behind a ``Cast`` to float32, which onnxruntime folds once at
session start. The file halves; the arithmetic stays float32.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def round_weights_to_fp16(module) -> None:
    import torch

    with torch.no_grad():
        for p in module.parameters():
            p.copy_(p.half().float())


def store_fp16(model: onnx.ModelProto, min_elements: int = 1024) -> onnx.ModelProto:
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = out.graph
    graph_inputs = {i.name for i in g.input}
    casts, keep = [], []
    for init in g.initializer:
        if init.data_type != TensorProto.FLOAT or init.name in graph_inputs:
            keep.append(init)
            continue
        a = numpy_helper.to_array(init)
        if a.size < min_elements or not np.array_equal(a.astype(np.float16).astype(np.float32), a):
            keep.append(init)
            continue
        keep.append(numpy_helper.from_array(a.astype(np.float16), init.name + "/fp16"))
        casts.append(helper.make_node("Cast", [init.name + "/fp16"], [init.name], to=TensorProto.FLOAT,
                                      name="fp16_storage/" + init.name))
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = casts + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    return out


def expand_fp16(model: onnx.ModelProto) -> onnx.ModelProto:
    """The inverse of :func:`store_fp16`: float32 initializers again, the Casts gone (quantisers
    and FLOP counters want to see a weight where a Conv or MatMul reads it)."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = out.graph
    inits = {t.name: t for t in g.initializer}
    expanded, casts = [], set()
    for node in g.node:
        if (node.op_type == "Cast" and node.name.startswith("fp16_storage/") and len(node.input) == 1
                and node.input[0] in inits and inits[node.input[0]].data_type == TensorProto.FLOAT16):
            a = numpy_helper.to_array(inits[node.input[0]]).astype(np.float32)
            expanded.append(numpy_helper.from_array(a, node.output[0]))
            casts.add(node.input[0])
    if not casts:
        return out
    keep_nodes = [n for n in g.node if not (n.op_type == "Cast" and n.input and n.input[0] in casts)]
    keep_inits = [t for t in g.initializer if t.name not in casts] + expanded
    del g.node[:]
    g.node.extend(keep_nodes)
    del g.initializer[:]
    g.initializer.extend(keep_inits)
    return out
