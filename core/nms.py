"""Rotated non-maximum suppression in the bird's-eye view, with exact rotated-rectangle IoU."""

from __future__ import annotations

import numpy as np

from .geometry import bev_iou_pairs

__all__ = ["rotated_nms", "grouped_nms"]


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
                max_detections: int | None = None) -> np.ndarray:
    """Greedy NMS: keep the best box, drop every remaining box whose BEV IoU with it exceeds ``iou_threshold``.

    Args:
        boxes (ndarray[M, 7 | 9 | 5]): x, y, z, l, w, h, yaw (and vx, vy; or x, y, l, w, yaw).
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
    bev = boxes[:, [0, 1, 3, 4, 6]] if boxes.shape[1] >= 7 else boxes
    # Best score first; equal scores by position, so the result depends on the set of boxes, not on their order
    # (two runtimes may list tied boxes differently).
    order = np.lexsort((bev[:, 1], bev[:, 0], -scores)) if len(bev) else np.zeros(0, dtype=np.int64)
    keep: list[int] = []
    limit = len(order) if max_detections is None else max_detections
    # Circumscribed radii give a cheap first test: boxes farther apart than their radii cannot overlap.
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


def grouped_nms(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, iou_threshold: float,
                max_detections: int | None, groups: tuple[tuple[int, ...], ...] | None) -> np.ndarray:
    """:func:`rotated_nms` over all boxes (``groups`` None), or within each group of labels on its own, each
    capped at ``max_detections`` (OpenPCDet's CenterHead: NMS per class group). Returns the kept indices, best
    first over all groups."""
    if groups is None:
        return rotated_nms(boxes, scores, iou_threshold, max_detections)
    labels = np.asarray(labels)
    kept = []
    for group in groups:
        members = np.nonzero(np.isin(labels, group))[0]
        if len(members):
            kept.append(members[rotated_nms(np.asarray(boxes)[members], np.asarray(scores)[members], iou_threshold,
                                            max_detections)])
    if not kept:
        return np.zeros(0, dtype=np.int64)
    order = np.concatenate(kept)
    return order[np.argsort(-np.asarray(scores, dtype=np.float64)[order], kind="stable")]
