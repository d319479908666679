"""Residual box coder, direction bins and anchors against hand-computed values."""

from __future__ import annotations

import math

import numpy as np

import pytest
import torch

from tadp.models.anchors import generate_anchors
from tadp.models.box_coder import SIZE_DELTA_CLAMP, apply_direction, decode_boxes, encode_boxes, limit_period
from tadp.models.config import AnchorConfig, preset


def test_encode_hand_computed():
    anchor = torch.tensor([10.0, 2.0, -1.0, 3.9, 1.6, 1.56, 0.0])
    box = torch.tensor([11.0, 1.0, -0.5, 4.2, 1.8, 1.5, 0.3])
    diagonal = math.hypot(3.9, 1.6)
    expected = [1 / diagonal, -1 / diagonal, 0.5 / 1.56, math.log(4.2 / 3.9), math.log(1.8 / 1.6),
                math.log(1.5 / 1.56), 0.3]
    torch.testing.assert_close(encode_boxes(box, anchor), torch.tensor(expected))


def test_round_trip():
    gen = torch.Generator().manual_seed(0)
    anchors = torch.cat([torch.rand(1000, 3, generator=gen) * 40, torch.rand(1000, 3, generator=gen) + 1,
                         torch.rand(1000, 1, generator=gen) * 3], dim=1).double()
    boxes = anchors + torch.randn(1000, 7, generator=gen).double() * 0.3
    boxes[:, 3:6] = boxes[:, 3:6].abs() + 0.1
    torch.testing.assert_close(decode_boxes(encode_boxes(boxes, anchors), anchors), boxes)


def test_decode_clamps_size_residuals_to_62_5_times_the_anchor():
    """A background anchor's residuals of +-40 decode to 62.5x / 1/62.5x the anchor's size, not 1e17 m or 1e-17 m;
    residuals inside the clamp decode as the plain formula, and only the clamped ones lose their gradient."""
    anchor = torch.tensor([10.0, 2.0, -1.0, 3.9, 1.6, 1.56, 0.0])
    deltas = torch.tensor([[0.0, 0.0, 0.0, 40.0, -40.0, 4.0, 0.0],
                           [0.0, 0.0, 0.0, -8.4, 0.5, -4.0, 0.0]], requires_grad=True)
    boxes = decode_boxes(deltas, anchor)
    assert math.isclose(SIZE_DELTA_CLAMP, math.log(62.5))
    expected = torch.tensor([[3.9 * 62.5, 1.6 / 62.5, 1.56 * math.exp(4.0)],
                             [3.9 / 62.5, 1.6 * math.exp(0.5), 1.56 * math.exp(-4.0)]])
    torch.testing.assert_close(boxes[:, 3:6], expected)
    boxes[:, 3:6].sum().backward()
    clamped = torch.tensor([[True, True, False], [True, False, False]])
    assert torch.all(deltas.grad[:, 3:6][clamped] == 0) and torch.all(deltas.grad[:, 3:6][~clamped] > 0)


@pytest.mark.parametrize("yaw", [-3.1, -math.pi / 2, -0.2, 0.0, 0.7, math.pi / 2 + 0.01, 3.0, 2 * math.pi - 0.1])
def test_direction_resolves_heading_across_the_wrap(yaw):
    """The regressed yaw is known modulo pi; the direction bin picks the half-turn, as OpenPCDet decodes it."""
    offset, limit, bins = 0.78539, 0.0, 2
    true = torch.tensor(yaw, dtype=torch.float64)
    direction_bin = torch.floor(limit_period(true - offset, 0.0, 2 * math.pi) / math.pi).long()
    for regressed in (true, true + math.pi, true - math.pi):  # the ambiguous regressions
        decoded = apply_direction(regressed, direction_bin, bins, offset, limit)
        assert math.isclose(math.remainder(float(decoded - true), 2 * math.pi), 0.0, abs_tol=1e-9)


@pytest.mark.parametrize("bins", [2, 3, 4])
def test_direction_bin_adds_whole_periods_from_the_offset(bins):
    """OpenPCDet's decoding, value for value (not modulo a turn): the regressed yaw wrapped into the period above
    ``dir_offset - limit * period``, plus ``bin`` periods."""
    offset, limit = 0.78539, 0.0
    period = 2 * math.pi / bins
    yaw = torch.tensor([-3.0, -0.5, 0.0, 0.9, 2.5, 6.0], dtype=torch.float64)
    for direction_bin in range(bins):
        decoded = apply_direction(yaw, torch.full((6,), direction_bin), bins, offset, limit)
        expected = [(y - offset) - math.floor((y - offset) / period + limit) * period + offset
                    + period * direction_bin for y in yaw.tolist()]
        np.testing.assert_allclose(decoded.numpy(), expected, rtol=0, atol=1e-12)
        assert ((decoded >= offset + direction_bin * period - 1e-12)
                & (decoded < offset + (direction_bin + 1) * period)).all()


def test_limit_period():
    values = torch.tensor([-4.0, -1.0, 0.0, 1.0, 3.5, 7.0])
    wrapped = limit_period(values, 0.5, math.pi)
    assert torch.all(wrapped >= -math.pi / 2) and torch.all(wrapped < math.pi / 2)
    torch.testing.assert_close(torch.remainder(wrapped - values, math.pi), torch.zeros(6), atol=1e-6, rtol=0)


def test_anchor_layout():
    config = preset("tadp_kitti_car")
    anchors = generate_anchors(config.anchors, config.voxel.point_range, config.bev_shape)
    h, w = config.bev_shape
    assert (h, w) == (200, 176) and anchors.shape == (200 * 176 * 2, 7)
    grid = anchors.view(h, w, 2, 7)
    torch.testing.assert_close(grid[0, 0, 0], torch.tensor([0.0, -40.0, -1.0, 3.9, 1.6, 1.56, 0.0]))
    torch.testing.assert_close(grid[0, 0, 1, 6], torch.tensor(math.pi / 2))
    torch.testing.assert_close(grid[-1, -1, 0, :2], torch.tensor([70.4, 40.0]))
    torch.testing.assert_close(grid[3, 5, 0, :2], torch.tensor([5 * 70.4 / 175, -40 + 3 * 80 / 199]))


def test_anchor_per_class_order():
    anchors = generate_anchors((AnchorConfig(), AnchorConfig("Pedestrian", (0.8, 0.6, 1.73), (0.0,), -0.6)),
                               (0, -1, -3, 1, 1, 1), (2, 2))
    grid = anchors.view(2, 2, 3, 7)
    assert grid[0, 0, 2, 3].item() == pytest.approx(0.8)
    assert grid[0, 0, 2, 2].item() == pytest.approx(-0.6 + 1.73 / 2)


def test_decode_decodes_the_top_anchors_exactly_as_decode_all():
    """decode() gathers only the selected anchors from the maps; its boxes must be decode_all()'s, bit for bit."""
    from tadp.models import build_model
    from tadp.models.heads import HeadMaps

    model = build_model("tiny")
    height, width = model.config.bev_shape
    per_location = model.anchors.shape[0] // (height * width)
    g = torch.Generator().manual_seed(0)
    maps = HeadMaps(torch.rand(1, per_location, height, width, generator=g),
                    torch.randn(1, per_location * 7, height, width, generator=g) * 0.3,
                    torch.randn(1, per_location * 2, height, width, generator=g),
                    torch.rand(1, per_location, height, width, generator=g) * 2 - 1)
    every = model.decode_all(maps)
    top = model.decode(maps)
    expected_scores, order = torch.topk(every.scores, model.config.post.pre_nms_top_k)
    kept = expected_scores >= model.config.post.score_threshold
    assert 0 < len(top.scores) == int(kept.sum())
    torch.testing.assert_close(top.scores, expected_scores[kept], rtol=0, atol=0)
    torch.testing.assert_close(top.boxes, every.boxes[order[kept]], rtol=0, atol=0)
    torch.testing.assert_close(top.labels, every.labels[order[kept]], rtol=0, atol=0)
