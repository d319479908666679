"""torch -> ONNX: the exporter, the parity check, and the op-layer benchmark. The model never imports this."""
