"""The runtime's Python API: an ONNX file in, boxes out, on onnxruntime (numpy only, no torch) or OpenVINO.

A backend runs the file (voxelization, network and decoding are all in the graph): :class:`OnnxBackend`
(:mod:`tadp.runtime.onnx_backend`) or ``OpenVinoBackend`` (:mod:`tadp.runtime.openvino_backend`, the optional
extra); :class:`Detector` is one inside the shared :class:`~tadp.core.pipeline.Pipeline` (rotated NMS, results,
KITTI labels)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tadp.core.pipeline import Box, DetectionResult, Pipeline
from tadp.core.points import InputError

from .metadata import ModelMetadata
from .onnx_backend import OnnxBackend

__all__ = ["Box", "DetectionResult", "Detector", "ServedModel", "OnnxBackend", "InputError", "RUNTIMES",
           "PRECISIONS", "create_backend"]


RUNTIMES = ("onnxruntime", "openvino")
PRECISIONS = ("f32", "bf16")


def create_backend(path: str | Path, runtime: str = "onnxruntime", precision: str = "f32",
                   threads: int | None = None, memory_arena: bool = True):
    """The backend that runs ``path``: onnxruntime (``f32`` only: its CPU provider has no bf16 kernels for this
    graph) or OpenVINO (``f32`` or ``bf16``). An int8 file runs its quantized operators in int8 on either."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if runtime == "onnxruntime":
        if precision != "f32":
            raise ValueError(f"onnxruntime runs this graph in f32 only; for {precision} use runtime='openvino'")
        return OnnxBackend(path, threads, memory_arena)
    from .openvino_backend import OpenVinoBackend

    return OpenVinoBackend(path, threads, precision)


class ServedModel(Pipeline):
    """A pipeline over a backend that runs one ``tadp export`` file: which runtime, file and metadata.

    :class:`Detector` runs the file here; the Ray service's ``RemoteDetector`` runs it on replicas."""

    @property
    def runtime(self) -> str:
        return self.backend.name

    @property
    def path(self) -> Path:
        return self.backend.path

    @property
    def sha256(self) -> str:
        return self.backend.sha256

    @property
    def metadata(self) -> ModelMetadata:
        return self.backend.metadata


class Detector(ServedModel):
    """Runs a ``tadp export`` file on the CPU and post-processes its boxes.

    Points outside the model's range are ignored by the graph; points with a NaN or infinite value are dropped
    and counted (:mod:`tadp.core.points`), so any cloud is accepted.

    Args:
        path: the ONNX file (float32, or int8 from ``tadp export --precision int8``).
        threads: inference threads (None: the runtime's default).
        memory_arena: onnxruntime's CPU memory arena (see :func:`tadp.runtime.session.create_session`).
        runtime: ``onnxruntime`` or ``openvino`` (an optional extra).
        precision: the floating-point arithmetic, ``f32`` or ``bf16`` (OpenVINO only).
    """

    def __init__(self, path: str | Path, threads: int | None = None, memory_arena: bool = True,
                 runtime: str = "onnxruntime", precision: str = "f32"):
        super().__init__(create_backend(path, runtime, precision, threads, memory_arena))

    @property
    def session(self):
        """The onnxruntime session (onnxruntime backend only)."""
        return self.backend.session

    def raw(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph's outputs before NMS: boxes ``[M, 7]``, scores ``[M]``, labels ``[M]``."""
        return self.backend.raw(points)
