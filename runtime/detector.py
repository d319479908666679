"""The runtime's Python API: an ONNX file in, boxes out. onnxruntime and numpy only."""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .contract import check_contract
from .metadata import ModelMetadata
from .nms import rotated_nms

__all__ = ["Box", "DetectionResult", "Detector", "InputError"]


class InputError(ValueError):
    """The points are not a ``[N, >= 4]`` array of numbers."""


@dataclass(frozen=True)
class Box:
    """One detection in the LiDAR frame: centre ``x, y, z`` (m), size ``l, w, h`` (m), heading ``yaw`` (rad),
    ``score`` and class index ``label`` (``name`` is its class name)."""

    x: float
    y: float
    z: float
    l: float
    w: float
    h: float
    yaw: float
    score: float
    label: int
    name: str

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class DetectionResult:
    boxes: list[Box]
    num_points: int
    timing_ms: dict = field(default_factory=dict)

    @property
    def array(self) -> np.ndarray:
        """``[K, 7]`` boxes."""
        return np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw] for b in self.boxes], dtype=np.float32).reshape(-1, 7)


def as_points(points) -> np.ndarray:
    """``[N, >= 4]`` numbers -> contiguous float32 ``[N, 4]`` (extra columns, e.g. ring or time, are dropped)."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 4:
        raise InputError(f"points must be [N, 4] (x, y, z, reflectance) or wider, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"points must be numbers, got dtype {array.dtype}")
    return np.ascontiguousarray(array[:, :4], dtype=np.float32)


class Detector:
    """Runs a ``tadp export`` file with onnxruntime on the CPU.

    The graph voxelizes, runs the network and decodes; this class adds rotated BEV NMS. Points outside the
    model's range and points with a NaN or infinite value are dropped inside the graph, so any finite or
    non-finite cloud is accepted.

    Args:
        path: the ONNX file. threads: onnxruntime intra-op threads (None: onnxruntime's default).
    """

    def __init__(self, path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        self.path = Path(path)
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        check_contract(self.session)
        self.metadata = ModelMetadata.from_props(self.session.get_modelmeta().custom_metadata_map)
        self.sha256 = hashlib.sha256(self.path.read_bytes()).hexdigest()

    def raw(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph's outputs before NMS: boxes ``[M, 7]``, scores ``[M]``, labels ``[M]``."""
        boxes, scores, labels = self.session.run(None, {"points": as_points(points)})
        return boxes, scores, labels

    def detect(self, points, score_threshold: float | None = None, nms_iou: float | None = None,
               max_detections: int | None = None) -> DetectionResult:
        """Boxes after NMS, best first. ``score_threshold`` can only raise the graph's own threshold."""
        meta = self.metadata
        cloud = as_points(points)
        start = time.perf_counter()
        boxes, scores, labels = self.session.run(None, {"points": cloud})
        inference = time.perf_counter()
        if score_threshold is not None:
            keep = scores >= score_threshold
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        keep = rotated_nms(boxes, scores, meta.nms_iou if nms_iou is None else nms_iou,
                           meta.max_detections if max_detections is None else max_detections)
        done = time.perf_counter()
        result = [Box(*(float(v) for v in boxes[i]), float(scores[i]), int(labels[i]),
                      meta.class_names[int(labels[i])]) for i in keep]
        return DetectionResult(result, len(cloud), {"inference": (inference - start) * 1e3,
                                                    "nms": (done - inference) * 1e3})
