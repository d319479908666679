"""Anchor boxes on the BEV grid, laid out as OpenPCDet's ``AnchorGenerator`` (align_center=False)."""

from __future__ import annotations

import torch

from .config import AnchorConfig

__all__ = ["generate_anchors", "anchors_per_location"]


def anchors_per_location(anchors: tuple[AnchorConfig, ...]) -> int:
    return sum(len(a.rotations) for a in anchors)


def generate_anchors(anchors: tuple[AnchorConfig, ...], point_range: tuple[float, ...],
                     bev_shape: tuple[int, int]) -> torch.Tensor:
    """Anchors ``[H * W * A, 7]`` as ``x, y, z, l, w, h, yaw`` (z is the box centre), ordered (y, x, class, yaw).

    Centres run from the range's lower to its upper edge in ``W`` (``H``) steps, both ends included, as in
    OpenPCDet; this is the order of the head's ``[B, A * 7, H, W]`` maps flattened channel-last.
    """
    height, width = bev_shape
    x0, y0, _, x1, y1, _ = point_range
    xs = x0 + torch.arange(width, dtype=torch.float64) * ((x1 - x0) / (width - 1))
    ys = y0 + torch.arange(height, dtype=torch.float64) * ((y1 - y0) / (height - 1))
    per_location = []
    for anchor in anchors:
        length, width_, h = anchor.size
        for yaw in anchor.rotations:
            per_location.append([anchor.bottom_height + h / 2, length, width_, h, yaw])
    spec = torch.tensor(per_location, dtype=torch.float64)  # [A, 5]: z, l, w, h, yaw
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    count = spec.shape[0]
    xy = torch.stack([grid_x, grid_y], dim=-1)[:, :, None, :].expand(height, width, count, 2)
    rest = spec[None, None].expand(height, width, count, 5)
    return torch.cat([xy, rest], dim=-1).reshape(-1, 7).float()
