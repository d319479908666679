"""Anchor target assignment with exact rotated BEV IoU."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tadp.core.geometry import bev_iou

__all__ = ["AnchorTargets", "assign_targets", "direction_targets"]


@dataclass
class AnchorTargets:
    """Per anchor: ``labels [A]`` (class index >= 0 positive, -1 background, -2 ignored) and ``matched [A]`` (the
    matched ground-truth box index, -1 where none)."""

    labels: np.ndarray
    matched: np.ndarray

    @property
    def positive(self) -> np.ndarray:
        return self.labels >= 0


def assign_targets(anchors: np.ndarray, gt_boxes: np.ndarray, gt_labels: np.ndarray, ignore_boxes: np.ndarray,
                   matched_threshold: float = 0.6, unmatched_threshold: float = 0.45) -> AnchorTargets:
    """SECOND's rule with rotated BEV IoU: an anchor is positive when its best IoU with a ground-truth box is at
    least ``matched_threshold``, and every box also claims its best anchor(s); background below
    ``unmatched_threshold``; in between ignored. Anchors that overlap an ignored box (a similar class) at least
    ``unmatched_threshold`` are ignored too, unless positive."""
    count = len(anchors)
    labels = np.full(count, -1, dtype=np.int64)
    matched = np.full(count, -1, dtype=np.int64)
    if len(gt_boxes):
        iou = bev_iou(anchors, gt_boxes)  # [A, G]
        best = iou.argmax(axis=1)
        best_iou = iou[np.arange(count), best]
        labels[(best_iou >= unmatched_threshold) & (best_iou < matched_threshold)] = -2
        positive = best_iou >= matched_threshold
        for g in range(len(gt_boxes)):  # each box claims its best anchors, even below the threshold
            top = iou[:, g].max()
            if top > 0:
                claim = np.nonzero(iou[:, g] == top)[0]
                positive[claim] = True
                best[claim] = g
        matched[positive] = best[positive]
        labels[positive] = gt_labels[best[positive]]
    if len(ignore_boxes):
        overlap = bev_iou(anchors, ignore_boxes).max(axis=1)
        labels[(overlap >= unmatched_threshold) & (labels < 0)] = -2
    return AnchorTargets(labels, matched)


def direction_targets(yaw: np.ndarray, num_bins: int, dir_offset: float) -> np.ndarray:
    """The direction bin of each ground-truth heading (OpenPCDet's ``get_direction_target``)."""
    period = 2 * math.pi / num_bins
    shifted = yaw - dir_offset
    wrapped = shifted - np.floor(shifted / (2 * math.pi)) * 2 * math.pi
    return np.clip(np.floor(wrapped / period).astype(np.int64), 0, num_bins - 1)
