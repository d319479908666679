"""One inference pipeline for every backend: points -> backend -> score threshold -> rotated NMS -> result.

A backend is anything with :class:`Backend`'s interface: the onnxruntime session
(:class:`tadp.runtime.onnx_backend.OnnxBackend`) on the runtime side, the PyTorch model
(:class:`tadp.models.backend.TorchBackend`) on the model side. Both return the graph's contract, decoded boxes
before NMS, so everything after that is written once, here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from .kitti import Calibration, labels_text
from .labels import lidar_predictions_to_objects
from .nms import grouped_nms
from .points import prepare_points

__all__ = ["BOX_SCHEMA", "Box", "ScoreCalibration", "PostProcessing", "DetectionResult", "Backend", "Pipeline",
           "postprocess", "with_recorded_choices", "OPERATING_THRESHOLD_KEY", "SCORE_CALIBRATION_KEY"]


# The version of a box's JSON form (:meth:`Box.as_dict`), which every output writes alike: the HTTP response,
# ``tadp detect`` and ``tadp detect-batch``; each document carries it as ``box_schema``.
BOX_SCHEMA = 1


@dataclass(frozen=True)
class Box:
    """One detection in the LiDAR frame: centre ``x, y, z`` (m), size ``l, w, h`` (m), heading ``yaw`` (rad),
    ``score``, ``label`` (the class name) and ``class_index`` (its index in the model's class names); ``vx, vy``
    (m/s) where the model predicts velocity, else None."""

    x: float
    y: float
    z: float
    l: float
    w: float
    h: float
    yaw: float
    score: float
    label: str
    class_index: int
    vx: float | None = None
    vy: float | None = None

    def as_dict(self) -> dict:
        """The box as every JSON output writes it (schema :data:`BOX_SCHEMA`): ``x, y, z, l, w, h, yaw, score,
        label`` (the class name), ``vx, vy`` (null without velocity)."""
        return {k: v for k, v in asdict(self).items() if k != "class_index"}

    @property
    def name(self) -> str:
        """The class name: :attr:`label` (the name of 0.1, kept for scripts written against it)."""
        return self.label


@dataclass(frozen=True)
class ScoreCalibration:
    """A monotone map of the graph's scores to calibrated ones (Platt scaling on the logit):
    ``p = sigmoid(slope * logit(s) + offset)``. Chosen by ``tadp calibrate`` so that a score reads as the share of
    detections at that score that are real cars; monotone, so it changes no ranking and no NMS decision."""

    slope: float
    offset: float

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(scores, dtype=np.float64), 1e-7, 1 - 1e-7)
        z = self.slope * np.log(s / (1 - s)) + self.offset
        return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)


@dataclass(frozen=True)
class PostProcessing:
    """What the runtime does after the graph. ``score_threshold`` is the graph's own (a request can only raise
    it); ``nms_iou`` and ``max_detections`` are the rotated-NMS defaults."""

    class_names: tuple[str, ...]
    score_threshold: float
    nms_iou: float
    max_detections: int
    # Labels suppressed together, each group on its own with its own max_detections (CenterPoint's per-head NMS);
    # None: one class-agnostic NMS over every box.
    groups: tuple[tuple[int, ...], ...] | None = None
    # The operating point a request gets when it names no threshold: chosen on a held-out split at export
    # (``tadp export --choose-threshold-on``) and recorded in the file; None: the graph's own threshold.
    operating_threshold: float | None = None
    # Applied to the graph's scores before any threshold; with it, ``score_threshold`` and
    # ``operating_threshold`` are on the calibrated scale.
    score_calibration: ScoreCalibration | None = None


OPERATING_THRESHOLD_KEY = "tadp.operating_threshold"
SCORE_CALIBRATION_KEY = "tadp.score_calibration"


def with_recorded_choices(post: PostProcessing, props: Mapping[str, str]) -> PostProcessing:
    """``post`` (the graph's own scores and threshold) with what a file's or a checkpoint's metadata records:
    the operating threshold (``tadp.operating_threshold``) and the score map (``tadp.score_calibration``); with a
    map, the graph's threshold is mapped onto the calibrated scale too."""
    operating = json.loads(props[OPERATING_THRESHOLD_KEY])["value"] if OPERATING_THRESHOLD_KEY in props else None
    mapping = None
    if SCORE_CALIBRATION_KEY in props:
        record = json.loads(props[SCORE_CALIBRATION_KEY])
        mapping = ScoreCalibration(float(record["slope"]), float(record["offset"]))
    floor = float(mapping(np.array([post.score_threshold]))[0]) if mapping else post.score_threshold
    return replace(post, score_threshold=floor, operating_threshold=operating, score_calibration=mapping)


@dataclass
class DetectionResult:
    """The detections of one cloud after NMS, best first.

    Attributes:
        array (ndarray[K, 7] float32): x, y, z, l, w, h, yaw (LiDAR frame, z at the centre); ``[K, 9]`` with the
            velocity vx, vy (m/s) where the model predicts it.
        scores (ndarray[K] float32), labels (ndarray[K] int64): index into ``class_names``.
        num_points: points received; num_points_dropped: of those, dropped as non-finite.
    """

    array: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: tuple[str, ...]
    num_points: int
    num_points_dropped: int = 0
    timing_ms: dict = field(default_factory=dict)

    @property
    def boxes(self) -> list[Box]:
        return [Box(*(float(v) for v in self.array[i, :7]), float(self.scores[i]),
                    self.class_names[int(self.labels[i])], int(self.labels[i]),
                    *(float(v) for v in self.array[i, 7:9]))
                for i in range(len(self.array))]

    def kitti_labels(self, calib: Calibration) -> str:
        """The detections as KITTI ``label_2`` lines in the camera frame of ``calib`` (boxes wholly outside
        image 2 are left out)."""
        return labels_text(lidar_predictions_to_objects(self.array[:, :7], self.scores, self.labels,
                                                             self.class_names, calib))


def postprocess(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, post: PostProcessing, *,
                score_threshold: float | None = None, nms_iou: float | None = None,
                max_detections: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes ``[M, 7 | 9]`` before NMS -> the kept ``(boxes [K, 7 | 9], scores [K], labels [K])``, best first.

    A box with a non-finite value is dropped first (it cannot be compared, nor sent as JSON). With
    ``post.groups`` each group of labels is suppressed on its own (and capped at ``max_detections``)."""
    keep = np.isfinite(boxes).all(axis=1) & np.isfinite(scores)
    if score_threshold is not None:
        keep &= scores >= score_threshold
    if not keep.all():
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
    order = grouped_nms(boxes, scores, labels, post.nms_iou if nms_iou is None else nms_iou,
                        post.max_detections if max_detections is None else max_detections, post.groups)
    return boxes[order].reshape(-1, boxes.shape[1] if boxes.ndim == 2 else 7), scores[order], labels[order]


class Backend(Protocol):
    """Points ``[N, 4]`` float32 (finite) -> the graph's contract: boxes ``[M, 7]``, scores ``[M]``, labels
    ``[M]``, decoded and thresholded but before NMS. ``weights`` says which weights ran."""

    name: str
    weights: str
    post: PostProcessing

    def raw(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class Pipeline:
    """Runs a :class:`Backend` and the shared post-processing."""

    def __init__(self, backend: Backend):
        self.backend = backend

    @property
    def post(self) -> PostProcessing:
        return self.backend.post

    def detect(self, points, score_threshold: float | None = None, nms_iou: float | None = None,
               max_detections: int | None = None) -> DetectionResult:
        """Boxes after NMS, best first. ``points``: any ``[N, >= 4]`` array (extra columns dropped; non-finite
        points dropped and counted). ``score_threshold`` can only raise the graph's own threshold; without it,
        the file's operating threshold applies where it records one."""
        received = np.asarray(points)
        cloud, dropped = prepare_points(received, getattr(self.backend, "columns", 4))
        start = time.perf_counter()
        boxes, scores, labels = self.backend.raw(cloud)
        if self.post.score_calibration is not None:
            scores = self.post.score_calibration(scores)
        inference = time.perf_counter()
        if score_threshold is None:
            score_threshold = self.post.operating_threshold
        boxes, scores, labels = postprocess(np.asarray(boxes), np.asarray(scores), np.asarray(labels), self.post,
                                            score_threshold=score_threshold, nms_iou=nms_iou,
                                            max_detections=max_detections)
        done = time.perf_counter()
        return DetectionResult(boxes.astype(np.float32), scores.astype(np.float32), labels.astype(np.int64),
                               self.post.class_names, len(received), dropped,
                               {"inference": (inference - start) * 1e3, "nms": (done - inference) * 1e3})
