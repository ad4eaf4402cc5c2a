"""int8 for the encoder: dynamic MatMul-only quantisation (ViT MatMuls gain most).

Only the encoder is quantised, before fusing: the head stays float32 and its inputs
stay feedable (a quantiser would otherwise treat the axis initializers as weights).
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import onnx

log = logging.getLogger(__name__)


def quantize_encoder_dynamic(encoder: onnx.ModelProto) -> onnx.ModelProto:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with tempfile.TemporaryDirectory() as tmp:
        src, pre, dst = Path(tmp, "enc.onnx"), Path(tmp, "enc.pre.onnx"), Path(tmp, "enc.int8.onnx")
        onnx.save(encoder, src)
        try:
            # symbolic shape inference fails on the TorchScript ViT graph (docs/design.md §8)
            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        except Exception as e:  # pre-processing is an optimisation, not a requirement
            log.warning("quantisation pre-processing failed (%s); quantising the raw graph", e)
            pre = src
        quantize_dynamic(str(pre), str(dst), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8,
                         per_channel=False)
        return onnx.load(str(dst))
