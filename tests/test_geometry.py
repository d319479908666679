"""Exact rotated IoU against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tadp.core.geometry import bev_iou, bev_iou_pairs, iou_3d, iou_3d_pairs, polygon_overlap_pairs


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0):
    return np.array([[x, y, z, l, w, h, yaw]])


def test_identical_boxes_give_exactly_one():
    for yaw in (0.0, 0.3, 1.234567, -2.9):
        b = box(3.3, -7.1, 0.2, 3.9, 1.6, 1.56, yaw)
        assert bev_iou(b, b)[0, 0] == 1.0
        assert iou_3d(b, b)[0, 0] == 1.0


def test_quarter_turn():
    # 4 x 2 and its 90-degree turn share a 2 x 2 square: IoU 4 / (8 + 8 - 4)
    assert bev_iou(box(), box(yaw=math.pi / 2))[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_half_turn_is_the_same_rectangle():
    assert bev_iou(box(), box(yaw=math.pi))[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_square_at_45_degrees():
    # A square and its 45-degree turn: the octagon's area is 8 (sqrt 2 - 1) a^2 / 4... for side 2, IoU = sqrt(2) / 2
    a, b = box(l=2, w=2), box(l=2, w=2, yaw=math.pi / 4)
    assert bev_iou(a, b)[0, 0] == pytest.approx(math.sqrt(2) / 2, abs=1e-12)


def test_touching_and_disjoint():
    assert bev_iou(box(), box(x=4.0))[0, 0] == 0.0  # sharing an edge
    assert bev_iou(box(), box(x=4.0, y=2.0))[0, 0] == 0.0  # sharing a corner
    assert bev_iou(box(), box(x=10.0))[0, 0] == 0.0


def test_containment_and_offsets():
    assert bev_iou(box(l=4, w=4), box(x=0.5, y=0.5, l=1, w=1, yaw=0.3))[0, 0] == pytest.approx(1 / 16, abs=1e-12)
    assert bev_iou(box(), box(x=1.0))[0, 0] == pytest.approx(6 / 10, abs=1e-12)


def test_3d_height_overlap():
    a, b = box(h=2.0), box(z=1.0, h=2.0)  # half the height overlaps
    assert iou_3d(a, b)[0, 0] == pytest.approx(8 / (16 + 16 - 8), abs=1e-12)
    assert iou_3d_pairs(a, b)[0] == pytest.approx(8 / 24, abs=1e-12)


def test_pairs_agree_with_matrix_and_are_symmetric():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(0, 6, (200, 2)), rng.uniform(-1, 1, 200), rng.uniform(1, 5, (200, 3)),
                         rng.uniform(-3, 3, 200)])
    b = a[rng.permutation(200)]
    pairs = bev_iou_pairs(a, b)
    assert np.allclose(pairs, np.diag(bev_iou(a, b)))
    assert np.allclose(pairs, bev_iou_pairs(b, a))
    assert np.all(polygon_overlap_pairs(a, b) <= np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]) + 1e-9)


def test_monte_carlo_overlap():
    rng = np.random.default_rng(1)
    a, b = box(l=3, w=1.5, yaw=0.4), box(x=0.7, y=0.4, l=2.5, w=2.0, yaw=-0.9)
    samples = rng.uniform(-3, 3, (400000, 2))

    def inside(p, bx):
        x, y, _, l, w, _, yaw = bx[0]
        d = p - [x, y]
        u = d[:, 0] * math.cos(yaw) + d[:, 1] * math.sin(yaw)
        v = -d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw)
        return (abs(u) <= l / 2) & (abs(v) <= w / 2)

    area = 36 * np.mean(inside(samples, a) & inside(samples, b))
    assert polygon_overlap_pairs(a, b)[0] == pytest.approx(area, rel=0.02)
