"""Rotated NMS against a slow reference, and against axis-aligned NMS at yaw 0 (they must agree)."""

from __future__ import annotations

import numpy as np
import pytest

from tadp.core.geometry import bev_iou
from tadp.core.nms import grouped_nms, rotated_nms


def expected_fn(boxes, scores, threshold, limit=None):
    """Greedy NMS one pair at a time."""
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    keep = []
    for i in order:
        if limit is not None and len(keep) >= limit:
            break
        if all(bev_iou(boxes[i:i + 1], boxes[j:j + 1])[0, 0] <= threshold for j in keep):
            keep.append(i)
    return keep


def axis_aligned_iou(a, b):
    ax0, ax1, ay0, ay1 = a[0] - a[3] / 2, a[0] + a[3] / 2, a[1] - a[4] / 2, a[1] + a[4] / 2
    bx0, bx1, by0, by1 = b[0] - b[3] / 2, b[0] + b[3] / 2, b[1] - b[4] / 2, b[1] + b[4] / 2
    inter = max(0, min(ax1, bx1) - max(ax0, bx0)) * max(0, min(ay1, by1) - max(ay0, by0))
    return inter / (a[3] * a[4] + b[3] * b[4] - inter)


def axis_aligned_nms(boxes, scores, threshold):
    keep = []
    for i in sorted(range(len(scores)), key=lambda i: -scores[i]):
        if all(axis_aligned_iou(boxes[i], boxes[j]) <= threshold for j in keep):
            keep.append(i)
    return keep


def random_boxes(rng, count, yaw=True):
    boxes = np.zeros((count, 7))
    boxes[:, :2] = rng.uniform(0, 20, (count, 2))
    boxes[:, 3] = rng.uniform(2, 5, count)
    boxes[:, 4] = rng.uniform(1, 2.5, count)
    boxes[:, 5] = 1.5
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, count) if yaw else 0.0
    return boxes, rng.uniform(0, 1, count)


@pytest.mark.parametrize("threshold", [0.01, 0.1, 0.5])
def test_matches_slow_reference(threshold):
    boxes, scores = random_boxes(np.random.default_rng(0), 150)
    assert rotated_nms(boxes, scores, threshold).tolist() == expected_fn(boxes, scores, threshold)


@pytest.mark.parametrize("threshold", [0.0, 0.2, 0.7])
def test_yaw_zero_equals_axis_aligned(threshold):
    boxes, scores = random_boxes(np.random.default_rng(1), 200, yaw=False)
    assert rotated_nms(boxes, scores, threshold).tolist() == axis_aligned_nms(boxes, scores, threshold)


def test_max_detections_and_empty():
    boxes, scores = random_boxes(np.random.default_rng(2), 50)
    assert rotated_nms(boxes, scores, 0.5, max_detections=3).tolist() == expected_fn(boxes, scores, 0.5, 3)
    assert rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.5).tolist() == []


def test_rotated_duplicate_is_suppressed_but_rotated_neighbour_kept():
    car = [10, 5, -1, 4, 1.6, 1.5, 0.3]
    same = [10, 5, -1, 4, 1.6, 1.5, 0.3 + np.pi]  # the same rectangle, heading reversed
    crossing = [10, 5, -1, 4, 1.6, 1.5, 0.3 + np.pi / 2]  # IoU 1.6^2 / (2 * 6.4 - 2.56) = 0.25
    keep = rotated_nms(np.array([car, same, crossing]), np.array([0.9, 0.8, 0.7]), 0.3)
    assert keep.tolist() == [0, 2]


def test_tied_scores_give_the_same_result_in_any_input_order():
    """Two runtimes may list boxes of equal score in different orders: NMS must depend only on the set."""
    rng = np.random.default_rng(0)
    boxes = np.zeros((40, 7))
    boxes[:, :2] = rng.uniform(0, 6, (40, 2))
    boxes[:, 2:6] = (0.0, 2.0, 1.0, 1.5)
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 40)
    scores = np.repeat([0.9, 0.5], 20)
    reference = rotated_nms(boxes, scores, 0.1)
    for seed in range(5):
        perm = np.random.default_rng(seed).permutation(40)
        kept = rotated_nms(boxes[perm], scores[perm], 0.1)
        assert sorted(perm[kept].tolist()) == sorted(reference.tolist())


def test_tied_scores_keep_the_box_of_smallest_x_then_smallest_y():
    """Of overlapping boxes of one score, the one kept is the first by x, then by y (the rule both runtimes'
    outputs are sorted by): here the order by y alone would keep another box."""
    boxes = np.array([[1.0, 0.0, 0, 4, 2, 1.5, 0], [0.5, 0.4, 0, 4, 2, 1.5, 0], [0.5, 0.3, 0, 4, 2, 1.5, 0]])
    scores = np.full(3, 0.7)
    assert rotated_nms(boxes, scores, 0.1).tolist() == [2]  # x 0.5 (two boxes), then y 0.3
    assert rotated_nms(boxes[:2], scores[:2], 0.1).tolist() == [1]  # by y alone it would be box 0


def test_grouped_nms_suppresses_within_groups_only():
    box = np.array([[0.0, 0, 0, 4, 2, 1.5, 0]])
    boxes = np.repeat(box, 3, axis=0)  # three identical boxes
    scores = np.array([0.9, 0.8, 0.7])
    labels = np.array([0, 1, 2])
    assert grouped_nms(boxes, scores, labels, 0.1, 10, None).tolist() == [0]  # class-agnostic
    assert grouped_nms(boxes, scores, labels, 0.1, 10, ((0, 1), (2,))).tolist() == [0, 2]
    assert grouped_nms(boxes, scores, labels, 0.1, 10, ((0,), (1,), (2,))).tolist() == [0, 1, 2]
    assert grouped_nms(boxes[:0], scores[:0], labels[:0], 0.1, 10, ((0,),)).tolist() == []
