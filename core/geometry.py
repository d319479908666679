"""Exact rotated-box overlap in the bird's-eye view and in 3-D, vectorised in numpy (float64).

Boxes are ``[..., 7]``: x, y, z, l, w, h, yaw in a right-handed frame with z up (the LiDAR frame); ``l`` runs
along the heading. BEV-only functions also accept ``[..., 5]``: x, y, l, w, yaw.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bev_corners", "polygon_overlap_pairs", "bev_iou_pairs", "bev_iou", "iou_3d", "iou_3d_pairs", "bev_overlap"]

_EPS = 1e-9


def _bev(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape[-1] in (7, 9):  # 9: with the velocity
        return boxes[..., [0, 1, 3, 4, 6]]
    if boxes.shape[-1] != 5:
        raise ValueError(f"boxes must be [..., 7] (x, y, z, l, w, h, yaw) or [..., 5], got {boxes.shape}")
    return boxes


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 4, 2]`` counter-clockwise, from ``[..., 5 | 7]`` boxes."""
    b = _bev(boxes)
    half = np.stack([b[..., 2], b[..., 3]], axis=-1)[..., None, :] / 2  # [..., 1, 2]
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    local = signs * half  # [..., 4, 2]
    cos, sin = np.cos(b[..., 4])[..., None], np.sin(b[..., 4])[..., None]
    x = local[..., 0] * cos - local[..., 1] * sin + b[..., None, 0]
    y = local[..., 0] * sin + local[..., 1] * cos + b[..., None, 1]
    return np.stack([x, y], axis=-1)


def _inside(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether ``points [P, K, 2]`` lie in ``boxes [P, 5]`` (boundary included, with a small tolerance)."""
    d = points - boxes[:, None, :2]
    cos, sin = np.cos(boxes[:, 4])[:, None], np.sin(boxes[:, 4])[:, None]
    u = d[..., 0] * cos + d[..., 1] * sin
    v = -d[..., 0] * sin + d[..., 1] * cos
    return (np.abs(u) <= boxes[:, None, 2] / 2 + _EPS) & (np.abs(v) <= boxes[:, None, 3] / 2 + _EPS)


def polygon_overlap_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact BEV intersection area of each pair ``a[i]``, ``b[i]`` (``[P, 5 | 7]`` each) -> ``[P]``.

    The intersection of two convex quadrilaterals is the convex hull of the corners of each inside the other
    and of the edge crossings; those candidates are ordered by angle about their mean and summed by the
    shoelace formula (absent candidates repeat the first one and add nothing)."""
    a, b = _bev(a), _bev(b)
    count = a.shape[0]
    if count == 0:
        return np.zeros(0)
    ca, cb = bev_corners(a), bev_corners(b)  # [P, 4, 2]
    # Edge crossings: segment i of a with segment j of b.
    pa, ra = ca, np.roll(ca, -1, axis=1) - ca  # [P, 4, 2]
    pb, rb = cb, np.roll(cb, -1, axis=1) - cb
    pa_, ra_ = pa[:, :, None], ra[:, :, None]  # [P, 4, 1, 2]
    pb_, rb_ = pb[:, None], rb[:, None]  # [P, 1, 4, 2]
    cross = ra_[..., 0] * rb_[..., 1] - ra_[..., 1] * rb_[..., 0]  # [P, 4, 4]
    qp = pb_ - pa_
    safe = np.where(np.abs(cross) > _EPS, cross, 1.0)
    t = (qp[..., 0] * rb_[..., 1] - qp[..., 1] * rb_[..., 0]) / safe
    s = (qp[..., 0] * ra_[..., 1] - qp[..., 1] * ra_[..., 0]) / safe
    hit = (np.abs(cross) > _EPS) & (t >= -_EPS) & (t <= 1 + _EPS) & (s >= -_EPS) & (s <= 1 + _EPS)
    crossings = (pa_ + t[..., None] * ra_).reshape(count, 16, 2)
    points = np.concatenate([ca, cb, crossings], axis=1)  # [P, 24, 2]
    valid = np.concatenate([_inside(ca, b), _inside(cb, a), hit.reshape(count, 16)], axis=1)
    n_valid = valid.sum(axis=1)
    centre = (points * valid[..., None]).sum(axis=1) / np.maximum(n_valid, 1)[:, None]
    angle = np.arctan2(points[..., 1] - centre[:, None, 1], points[..., 0] - centre[:, None, 0])
    angle = np.where(valid, angle, np.inf)
    order = np.argsort(angle, axis=1, kind="stable")
    points = np.take_along_axis(points, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    points = np.where(valid[..., None], points, points[:, :1])
    nxt = np.roll(points, -1, axis=1)
    area = 0.5 * np.abs((points[..., 0] * nxt[..., 1] - nxt[..., 0] * points[..., 1]).sum(axis=1))
    return np.where(n_valid >= 3, area, 0.0)


def bev_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU of each pair ``[P]``; identical boxes give exactly 1."""
    a, b = _bev(a), _bev(b)
    inter = polygon_overlap_pairs(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.where(np.all(a == b, axis=1), 1.0, np.clip(iou, 0.0, 1.0))


def _candidate_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs whose circumscribed circles meet (all others have zero overlap)."""
    ra = np.hypot(a[:, 2], a[:, 3]) / 2
    rb = np.hypot(b[:, 2], b[:, 3]) / 2
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    return np.nonzero(dist <= ra[:, None] + rb[None, :] + _EPS)


# Candidate pairs evaluated at a time: the clipping keeps ~100 float64 values per pair, so dense clusters of boxes
# (thousands of overlapping pre-NMS boxes) stay within ~150 MB.
_PAIR_CHUNK = 200_000


def _pairwise(a: np.ndarray, b: np.ndarray, pairs_fn) -> np.ndarray:
    a, b = _bev(a).reshape(-1, 5), _bev(b).reshape(-1, 5)
    out = np.zeros((len(a), len(b)))
    if len(a) and len(b):
        i, j = _candidate_pairs(a, b)
        for start in range(0, len(i), _PAIR_CHUNK):
            ci, cj = i[start:start + _PAIR_CHUNK], j[start:start + _PAIR_CHUNK]
            out[ci, cj] = pairs_fn(a[ci], b[cj])
    return out


def bev_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV intersection areas ``[N, M]``."""
    return _pairwise(a, b, polygon_overlap_pairs)


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV IoU ``[N, M]`` of ``a [N, 5 | 7]`` and ``b [M, 5 | 7]``."""
    return _pairwise(a, b, bev_iou_pairs)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3-D IoU ``[N, M]`` of ``[N, 7]`` and ``[M, 7]`` boxes (z at the centre): BEV overlap times
    height overlap over the union of volumes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    inter = bev_overlap(a, b)
    top = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    bottom = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    inter = inter * np.clip(top - bottom, 0, None)
    vol_a = a[:, 3] * a[:, 4] * a[:, 5]
    vol_b = b[:, 3] * b[:, 4] * b[:, 5]
    union = vol_a[:, None] + vol_b[None, :] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    identical = np.all(a[:, None, :] == b[None, :, :], axis=-1)
    return np.where(identical, 1.0, np.clip(iou, 0.0, 1.0))


def iou_3d_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-D IoU of each pair ``a[i]``, ``b[i]`` (``[P, 7]`` each) -> ``[P]``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    inter = polygon_overlap_pairs(a, b)
    top = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    inter = inter * np.clip(top - bottom, 0, None)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.where(np.all(a == b, axis=1), 1.0, np.clip(iou, 0.0, 1.0))
