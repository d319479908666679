"""TADP: export sparse-convolution LiDAR detectors to one standard-operator ONNX file, prove parity, serve it.

Rooms (each its own top-level folder, installed under this namespace; the allowed imports are in docs/architecture.md and
enforced by ``tests/test_layering.py``): ``tadp.core`` (the torch-free base: formats, geometry, pipeline, KITTI,
evaluation), ``tadp.models`` (PyTorch model, op layer, training), ``tadp.export`` (torch -> ONNX, parity),
``tadp.runtime`` (onnxruntime backend, no torch), ``tadp.service`` (HTTP API), ``tadp.bench`` (benchmarks).
"""

__version__ = "0.1.0"
