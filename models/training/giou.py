"""Generalized IoU of rotated 3-D boxes in torch, differentiable, and the paper's GIoU loss (Eq. 4).

``L_giou = SmoothL1(1 - GIoU)`` with ``GIoU = IoU - (C - U) / C`` (Rezatofighi et al., CVPR 2019): ``U`` the
union volume, ``C`` the volume of an enclosing box. For rotated boxes we take the smaller of the two BEV
rectangles around both boxes' corners aligned with either box's heading, times the vertical extent of both:
it encloses both, equals the box itself for identical boxes (GIoU 1), and is smooth almost everywhere.

The BEV intersection is the exact convex polygon: the corners of each box inside the other and the edge
crossings, ordered by angle about their mean and summed by the shoelace formula (candidates that do not exist
repeat the first one and add nothing), the construction of :func:`tadp.core.geometry.polygon_overlap_pairs`
written with differentiable torch ops.

Boxes are ``[N, 7]``: x, y, z (centre), l, w, h, yaw in the LiDAR frame; ``l`` runs along the heading.
"""

from __future__ import annotations

import torch

__all__ = ["bev_corners", "rotated_overlap_bev", "giou_3d", "giou_loss"]

_EPS = 1e-6


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """Corners ``[N, 4, 2]`` counter-clockwise."""
    x, y, l, w, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    signs = boxes.new_tensor([[1, 1], [-1, 1], [-1, -1], [1, -1]])
    local = signs * torch.stack([l, w], dim=-1)[:, None, :] / 2
    cos, sin = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    return torch.stack([local[..., 0] * cos - local[..., 1] * sin + x[:, None],
                        local[..., 0] * sin + local[..., 1] * cos + y[:, None]], dim=-1)


def _inside(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Whether ``points [N, K, 2]`` lie in ``boxes [N, 7]`` (boundary included)."""
    d = points - boxes[:, None, :2]
    cos, sin = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    u = d[..., 0] * cos + d[..., 1] * sin
    v = -d[..., 0] * sin + d[..., 1] * cos
    return (u.abs() <= boxes[:, None, 3] / 2 + _EPS) & (v.abs() <= boxes[:, None, 4] / 2 + _EPS)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def rotated_overlap_bev(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of each pair ``a[i]``, ``b[i]`` -> ``[N]``."""
    ca, cb = bev_corners(a), bev_corners(b)
    ra, rb = torch.roll(ca, -1, dims=1) - ca, torch.roll(cb, -1, dims=1) - cb  # edge vectors [N, 4, 2]
    pa, pb, ea, eb = ca[:, :, None], cb[:, None], ra[:, :, None], rb[:, None]  # [N, 4, 1, 2] / [N, 1, 4, 2]
    denom = _cross(ea, eb)  # [N, 4, 4]
    parallel = denom.abs() < _EPS
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = _cross(pb - pa, eb) / safe
    u = _cross(pb - pa, ea) / safe
    crossing = ~parallel & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    crossings = (pa + t[..., None] * ea).reshape(len(a), 16, 2)
    points = torch.cat([ca, cb, crossings], dim=1)  # [N, 24, 2]
    valid = torch.cat([_inside(ca, b), _inside(cb, a), crossing.reshape(len(a), 16)], dim=1)
    count = valid.sum(dim=1, keepdim=True).clamp(min=1)
    centre = (points * valid[..., None]).sum(dim=1, keepdim=True) / count[..., None]
    with torch.no_grad():  # the order is a choice, not a function to differentiate
        rel = (points - centre).detach()
        angle = torch.where(valid, torch.atan2(rel[..., 1], rel[..., 0]), torch.full_like(rel[..., 0], 10.0))
        order = torch.argsort(angle, dim=1)
    ordered = torch.gather(points, 1, order[..., None].expand(-1, -1, 2))
    ordered_valid = torch.gather(valid, 1, order)
    ordered = torch.where(ordered_valid[..., None], ordered, ordered[:, :1])  # absent: repeat the first
    area = 0.5 * _cross(ordered, torch.roll(ordered, -1, dims=1)).sum(dim=1)
    return torch.where(valid.sum(dim=1) >= 3, area.abs(), torch.zeros_like(area))


def giou_3d(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(IoU [N], GIoU [N])`` of each pair of rotated 3-D boxes."""
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    intersection = rotated_overlap_bev(a, b) * (top - bottom).clamp(min=0)
    volume_a, volume_b = a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5]
    union = (volume_a + volume_b - intersection).clamp(min=_EPS)
    corners = torch.cat([bev_corners(a), bev_corners(b)], dim=1)  # [N, 8, 2]
    areas = []
    for yaw in (a[:, 6], b[:, 6]):  # the enclosing rectangle in each box's own frame
        cos, sin = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
        u = corners[..., 0] * cos + corners[..., 1] * sin
        v = -corners[..., 0] * sin + corners[..., 1] * cos
        areas.append((u.amax(dim=1) - u.amin(dim=1)) * (v.amax(dim=1) - v.amin(dim=1)))
    height = torch.maximum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2) - \
        torch.minimum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    enclosing = (torch.minimum(*areas) * height).clamp(min=_EPS)
    iou = intersection / union
    return iou, iou - (enclosing - union) / enclosing


def giou_loss(pred: torch.Tensor, target: torch.Tensor, smooth_l1) -> torch.Tensor:
    """Eq. 4: ``SmoothL1(1 - GIoU(pred, target))`` summed over the pairs."""
    if len(pred) == 0:
        return pred.sum() * 0
    _, giou = giou_3d(pred, target)
    return smooth_l1(1 - giou).sum()
