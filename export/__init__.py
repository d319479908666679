"""torch -> ONNX: the adapters, the exporter and the parity check. The model never imports this."""
