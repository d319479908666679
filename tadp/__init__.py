"""TADP: export sparse-convolution LiDAR detectors to one standard-operator ONNX file, prove parity, serve it.

Layers (each its own top-level folder, installed under this namespace):
``tadp.models`` (PyTorch model, op layer, training), ``tadp.export`` (torch -> ONNX, parity),
``tadp.runtime`` (onnxruntime backend, no torch), ``tadp.service`` (HTTP API).
"""

__version__ = "0.1.0"
