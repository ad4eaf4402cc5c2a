"""A tiny encoder written directly in ONNX, for tests that must not need torch.

Average-pool to a 4×4 grid of colours, flatten, project to D with fixed random weights:
cheap, deterministic, and it does tell colours and layouts apart.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def toy_weights(dim: int = 16, seed: int = 0, grid: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(3 * grid * grid, dim)).astype(np.float32)
    b = rng.normal(size=(dim,)).astype(np.float32) * 0.1
    return w, b


def toy_features(pixels: np.ndarray, dim: int = 16, seed: int = 0, grid: int = 4) -> np.ndarray:
    """The toy encoder in numpy (normalised NCHW pixels → features): a reference that is not a graph."""
    n, c, s, _ = pixels.shape
    k = s // grid
    pooled = pixels[:, :, :grid * k, :grid * k].reshape(n, c, grid, k, grid, k).mean(axis=(3, 5), dtype=np.float64)
    w, b = toy_weights(dim, seed, grid)
    out: np.ndarray = (pooled.reshape(n, -1) @ w.astype(np.float64) + b).astype(np.float32)
    return out


def toy_encoder(size: int = 64, dim: int = 16, seed: int = 0, grid: int = 4) -> onnx.ModelProto:
    w, b = toy_weights(dim, seed, grid)
    k = size // grid
    nodes = [
        helper.make_node("AveragePool", ["pixels"], ["pooled"], kernel_shape=[k, k], strides=[k, k], name="pool"),
        helper.make_node("Flatten", ["pooled"], ["flat"], axis=1, name="flatten"),
        helper.make_node("MatMul", ["flat", "proj_w"], ["proj"], name="proj"),
        helper.make_node("Add", ["proj", "proj_b"], ["features"], name="bias"),
    ]
    graph = helper.make_graph(
        nodes, "toy_encoder",
        [helper.make_tensor_value_info("pixels", TensorProto.FLOAT, ["N", 3, size, size])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", dim])],
        [numpy_helper.from_array(w, "proj_w"), numpy_helper.from_array(b, "proj_b")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
