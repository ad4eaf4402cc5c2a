"""Build the fused ONNX graph (encoder + A4D head), quantise it, prove parity."""
