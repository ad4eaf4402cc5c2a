"""int8 for the encoder, three ways, each tried only where it can pay and kept only if the gate passes.

- :func:`quantize_encoder_dynamic`: dynamic, MatMul-only (transformer MatMuls gain most),
  per-tensor or per-channel, all MatMuls or a chosen set (export/sensitivity.py).
- :func:`quantize_encoder_static`: static QDQ with per-channel weights, activations
  calibrated on real dataset crops, for convolutional encoders.
- :func:`quantize_encoder_nncf`: NNCF post-training quantisation (the ``openvino`` extra),
  a QDQ graph OpenVINO runs with its int8 kernels.

Only the encoder is quantised, before fusing: the head stays float32 and its inputs stay
feedable (a quantiser would otherwise treat the axis initializers as weights).
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx

log = logging.getLogger(__name__)


def _pre_processed(encoder: onnx.ModelProto, tmp: str) -> Path:
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, pre = Path(tmp, "enc.onnx"), Path(tmp, "enc.pre.onnx")
    onnx.save(encoder, src)
    try:
        # symbolic shape inference fails on the TorchScript ViT graph (docs/design.md §8)
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    except Exception as e:  # pre-processing is an optimisation, not a requirement
        log.warning("quantisation pre-processing failed (%s); quantising the raw graph", e)
        return src
    return pre


def quantize_encoder_dynamic(encoder: onnx.ModelProto, *, per_channel: bool = False,
                             only: tuple[str, ...] | None = None, exclude: tuple[str, ...] = ()) -> onnx.ModelProto:
    """Dynamic int8 MatMuls. ``only`` / ``exclude`` name encoder nodes: a sensitivity scan
    quantises one block at a time, a mixed-precision graph keeps its sensitive blocks float."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        pre, dst = _pre_processed(encoder, tmp), Path(tmp, "enc.int8.onnx")
        renamed = _renamed(onnx.load(str(pre))) if only is not None or exclude else {}
        quantize_dynamic(str(pre), str(dst), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8,
                         per_channel=per_channel,
                         nodes_to_quantize=None if only is None else [m for n in only for m in renamed.get(n, [n])],
                         nodes_to_exclude=[m for n in exclude for m in renamed.get(n, [n])] or None)
        return onnx.load(str(dst))


def _renamed(pre: onnx.ModelProto) -> dict[str, list[str]]:
    """Encoder node name → the names pre-processing gave it (a MatMul fused with its Add becomes the
    Gemm ``<name>/MatMulAddFusion``, which the quantiser splits again into ``…_MatMul``), so nodes
    chosen on the exported graph are found after it."""
    out: dict[str, list[str]] = {}
    for n in pre.graph.node:
        if n.op_type in ("MatMul", "Gemm") and n.name:
            names = [n.name] if n.op_type == "MatMul" else [n.name, n.name + "_MatMul"]
            out.setdefault(n.name.split("/MatMulAddFusion")[0], []).extend(names)
    return out


def encoder_input_name(encoder: onnx.ModelProto) -> str:
    inits = {t.name for t in encoder.graph.initializer}
    return next(i.name for i in encoder.graph.input if i.name not in inits)


def _batches(pixels: np.ndarray, batch: int) -> Iterator[np.ndarray]:
    for i in range(0, len(pixels), batch):
        yield np.ascontiguousarray(pixels[i:i + batch], dtype=np.float32)


class CropReader:
    """onnxruntime's CalibrationDataReader over normalised crops ``[n, 3, S, S]``."""

    def __init__(self, input_name: str, pixels: np.ndarray, batch: int = 8):
        self.input_name, self.pixels, self.batch = input_name, pixels, batch
        self._it = _batches(pixels, batch)

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._it, None)
        return None if x is None else {self.input_name: x}

    def rewind(self) -> None:
        self._it = _batches(self.pixels, self.batch)


def quantize_encoder_static(encoder: onnx.ModelProto, calib_pixels: np.ndarray, *, per_channel: bool = True,
                            method: str = "minmax", exclude: tuple[str, ...] = (),
                            op_types: tuple[str, ...] | None = None) -> onnx.ModelProto:
    """Static QDQ: uint8 activations, int8 per-channel weights (what ORT recommends on VNNI CPUs),
    activation ranges from ``calib_pixels`` (normalised real crops, never random images).

    ``exclude`` names encoder nodes to keep in float (e.g. the stem and the projection).
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    methods = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
               "percentile": CalibrationMethod.Percentile}
    if method not in methods:
        raise ValueError(f"calibration method must be one of {sorted(methods)}, got {method!r}")

    class Reader(CropReader, CalibrationDataReader):  # the ABC wants get_next; CropReader has it
        pass

    with tempfile.TemporaryDirectory() as tmp:
        pre, dst = _pre_processed(encoder, tmp), Path(tmp, "enc.qdq.onnx")
        # Entropy/Percentile keep a histogram per tensor; calibrate batch by batch all the same
        extra: dict[str, Any] = {"CalibMovingAverage": False, "CalibTensorRangeSymmetric": False}
        if method == "percentile":
            extra["CalibPercentile"] = 99.999
        quantize_static(str(pre), str(dst), Reader(encoder_input_name(encoder), calib_pixels),
                        quant_format=QuantFormat.QDQ, per_channel=per_channel, reduce_range=False,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=list(op_types) if op_types else None,
                        nodes_to_exclude=list(exclude) or None, calibrate_method=methods[method],
                        extra_options=extra)
        return onnx.load(str(dst))


def quantize_encoder_nncf(encoder: onnx.ModelProto, calib_pixels: np.ndarray, *, transformer: bool = False,
                          subset: int | None = None, fast_bias_correction: bool = True) -> onnx.ModelProto:
    """NNCF post-training quantisation of the ONNX encoder (its ONNX backend), calibrated on
    ``calib_pixels``. The result is a QDQ graph: OpenVINO runs it in int8, onnxruntime can too."""
    # nncf reports usage over the network unless told it runs in CI; a robot or build box has none
    os.environ.setdefault("NNCF_CI", "1")
    import nncf

    name = encoder_input_name(encoder)
    data = nncf.Dataset(list(_batches(calib_pixels, 1)), lambda x: {name: x})
    kw = {"model_type": nncf.ModelType.TRANSFORMER} if transformer else {}
    q = nncf.quantize(encoder, data, subset_size=subset or len(calib_pixels),
                      fast_bias_correction=fast_bias_correction, **kw)
    out: onnx.ModelProto = q
    return out
