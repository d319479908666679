"""The onnxruntime backend: a ``tadp export`` file in an onnxruntime session (the default runtime, and the
reference). :mod:`tadp.runtime.openvino_backend` is the other runtime's; :class:`tadp.runtime.detector.Detector`
runs either in the shared pipeline."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from tadp.core.points import as_points

from .contract import check_contract
from .metadata import ModelMetadata
from .session import create_session

__all__ = ["OnnxBackend"]


class OnnxBackend:
    """A ``tadp export`` file in an onnxruntime session, its contract checked and its metadata read.

    Args:
        path: the ONNX file. threads: onnxruntime intra-op threads (None: onnxruntime's default).
    Raises:
        ContractError: the file's inputs or outputs differ from the contract.
        ValueError: the file is not a tadp export (its metadata lacks the configuration).
    """

    name = "onnxruntime"

    def __init__(self, path: str | Path, threads: int | None = None, memory_arena: bool = True):
        self.path = Path(path)
        data = self.path.read_bytes()
        self.sha256 = hashlib.sha256(data).hexdigest()
        self.session = create_session(data, threads, memory_arena=memory_arena)
        check_contract(self.session)
        self.metadata = ModelMetadata.from_props(self.session.get_modelmeta().custom_metadata_map)
        self.post = self.metadata.post
        self.weights = self.metadata.weights
        self.columns = self.metadata.columns
        self.point_columns = self.metadata.point_columns

    def raw(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph's outputs before NMS: boxes ``[M, 7 | 9]``, scores ``[M]``, labels ``[M]``."""
        boxes, scores, labels = self.session.run(None, {"points": as_points(points, self.columns)})
        return boxes, scores, labels
