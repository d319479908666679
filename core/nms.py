"""Rotated non-maximum suppression in the bird's-eye view, with exact rotated-rectangle IoU."""

from __future__ import annotations

import numpy as np

from .geometry import bev_iou_pairs

__all__ = ["rotated_nms"]


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
                max_detections: int | None = None) -> np.ndarray:
    """Greedy NMS: keep the best box, drop every remaining box whose BEV IoU with it exceeds ``iou_threshold``.

    Args:
        boxes (ndarray[M, 7 | 5]): x, y, z, l, w, h, yaw (or x, y, l, w, yaw).
        scores (ndarray[M]).
        iou_threshold: suppress when IoU > this.
        max_detections: stop after this many kept boxes (None: no limit).

    Returns:
        ndarray[K] int64: indices of the kept boxes, best first.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64)
    if boxes.ndim != 2 or len(boxes) != len(scores):
        raise ValueError(f"boxes [M, 7] and scores [M] expected, got {boxes.shape} and {scores.shape}")
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    limit = len(order) if max_detections is None else max_detections
    # Circumscribed radii give a cheap first test: boxes farther apart than their radii cannot overlap.
    bev = boxes[:, [0, 1, 3, 4, 6]] if boxes.shape[1] == 7 else boxes
    radius = np.hypot(bev[:, 2], bev[:, 3]) / 2
    while len(order) and len(keep) < limit:
        best, rest = order[0], order[1:]
        keep.append(int(best))
        if not len(rest):
            break
        near = np.hypot(bev[rest, 0] - bev[best, 0], bev[rest, 1] - bev[best, 1]) <= radius[rest] + radius[best]
        suppress = np.zeros(len(rest), dtype=bool)
        if near.any():
            candidates = rest[near]
            iou = bev_iou_pairs(np.repeat(bev[best][None], len(candidates), axis=0), bev[candidates])
            suppress[np.nonzero(near)[0]] = iou > iou_threshold
        order = rest[~suppress]
    return np.array(keep, dtype=np.int64)
