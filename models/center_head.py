"""CenterPoint's head (OpenPCDet ``CenterHead``): a shared 3x3 conv, then per class group a ``SeparateHead`` of
heatmap and regression branches; decoding of the heatmap peaks into boxes, inside the graph.

Decoding follows OpenPCDet's ``centernet_utils.decode_bbox_from_heatmap`` without circle NMS: per group, the
top ``K`` locations of each class, then the top ``K`` of those over the group's classes; the box is the cell plus
the regressed sub-cell ``center`` offset, times ``feature_map_stride * voxel_size``, plus the range's corner;
``center_z`` as regressed, ``dim`` exponentiated, yaw ``atan2(sin, cos)``, and the velocity where the head has
one. A box is kept when its score is strictly above ``score_threshold`` and its centre lies within
``post_center_limit_range``; the runtime then applies NMS within each group, as OpenPCDet does.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import CenterHeadConfig

__all__ = ["SeparateHead", "CenterHead", "decode_heatmaps", "decode_every_location", "CenterMaps"]


class CenterMaps:
    """Raw CenterHead outputs of one batch, per class group.

    Attributes:
        heatmaps (list[Tensor[B, C_g, H, W]]): class probabilities (sigmoid of the heatmap logits).
        regression (list[Tensor[B, R, H, W]]): ``center`` (2), ``center_z`` (1), ``dim`` (3, log sizes),
            ``rot`` (2: cos, sin), and ``vel`` (2) where the head predicts it, in that order.
    """

    def __init__(self, heatmaps: list[torch.Tensor], regression: list[torch.Tensor]):
        self.heatmaps = heatmaps
        self.regression = regression

    # The stage-debug export and the parity report read these, as for the anchor heads' HeadMaps.
    @property
    def cls_probs(self) -> torch.Tensor:
        return torch.cat(self.heatmaps, dim=1)

    @property
    def box(self) -> torch.Tensor:
        return torch.cat(self.regression, dim=1)

    @property
    def dir(self) -> torch.Tensor:  # no direction classifier: the yaw is regressed as (cos, sin)
        return self.heatmaps[0].new_zeros(0)

    iou = None


class SeparateHead(nn.Module):
    """One class group's branches, each ``(num_conv - 1) x (Conv3x3, BatchNorm2d, ReLU)`` then a 3x3 conv with bias
    (OpenPCDet names: ``<branch>.<k>.0`` conv, ``<branch>.<k>.1`` BatchNorm, ``<branch>.<num_conv - 1>`` the last
    conv). BatchNorm2d has PyTorch's defaults (eps 1e-5), as in OpenPCDet's CenterHead."""

    def __init__(self, in_channels: int, branches: dict[str, tuple[int, int]], use_bias: bool):
        super().__init__()
        self.branch_names = tuple(branches)
        for name, (out_channels, num_conv) in branches.items():
            layers: list[nn.Module] = [
                nn.Sequential(nn.Conv2d(in_channels, in_channels, 3, padding=1, bias=use_bias),
                              nn.BatchNorm2d(in_channels), nn.ReLU())
                for _ in range(num_conv - 1)]
            layers.append(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=True))
            branch = nn.Sequential(*layers)
            if name == "hm":
                nn.init.constant_(branch[-1].bias, -2.19)
            setattr(self, name, branch)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name)(x) for name in self.branch_names}


class CenterHead(nn.Module):
    """``shared_conv`` (Conv3x3 with bias if ``use_bias_before_norm``, BatchNorm2d, ReLU) and ``heads_list``, one
    :class:`SeparateHead` per class group.

    Args:
        x (Tensor[B, C, H, W]): the BEV neck's features.

    Returns:
        :class:`CenterMaps`.
    """

    def __init__(self, config: CenterHeadConfig, in_channels: int):
        super().__init__()
        self.config = config
        width = config.shared_conv_channel
        self.shared_conv = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1, bias=config.use_bias_before_norm),
            nn.BatchNorm2d(width), nn.ReLU())
        branches = {name: (out, convs) for name, out, convs in config.head_dict}
        self.heads_list = nn.ModuleList(
            SeparateHead(width, {**branches, "hm": (len(names), config.num_hm_conv)}, config.use_bias_before_norm)
            for names in config.class_names_each_head)

    def forward(self, x: torch.Tensor, geometric: torch.Tensor | None = None) -> CenterMaps:
        x = self.shared_conv(x)
        heatmaps, regression = [], []
        order = self.config.head_order
        for head in self.heads_list:
            out = head(x)
            heatmaps.append(torch.sigmoid(out["hm"].float()))
            regression.append(torch.cat([out[name] for name in order], dim=1).float())
        return CenterMaps(heatmaps, regression)


def _decode_group(heatmap: torch.Tensor, regression: torch.Tensor, config: CenterHeadConfig,
                  voxel_size: tuple[float, ...], point_range: tuple[float, ...], stride: int, k: int,
                  class_offset: int, score_threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One class group of batch 1 -> (boxes [M, 7 | 9], scores [M], labels [M]); the two-stage top-K of
    OpenPCDet's ``_topk``, then the masks."""
    num_classes, height, width = heatmap.shape[1:]
    locations = height * width
    k = min(k, locations)
    per_class, per_class_index = torch.topk(heatmap[0].reshape(num_classes, locations), k)  # [C, K]
    scores, flat = torch.topk(per_class.reshape(-1), k)  # over the group's classes
    classes = flat // k  # non-negative operands: plain integer division
    location = per_class_index.reshape(-1).index_select(0, flat)
    ys = (location // width).to(heatmap.dtype)
    xs = (location - (location // width) * width).to(heatmap.dtype)
    channels = regression.shape[1]
    values = regression[0].reshape(channels, locations).index_select(1, location).t()  # [K, R]
    # OpenPCDet's order of operations: ((cell + offset) * stride) * voxel_size + range corner.
    x = (xs + values[:, 0]) * stride * voxel_size[0] + point_range[0]
    y = (ys + values[:, 1]) * stride * voxel_size[1] + point_range[1]
    z = values[:, 2]
    dims = torch.exp(values[:, 3:6])
    yaw = torch.atan2(values[:, 7], values[:, 6])
    parts = [x[:, None], y[:, None], z[:, None], dims, yaw[:, None]]
    if "vel" in config.head_order:
        parts.append(values[:, 8:10])
    boxes = torch.cat(parts, dim=1)
    limit = config.post_center_limit_range
    keep = scores > score_threshold
    for axis in range(3):
        keep = keep & (boxes[:, axis] >= limit[axis]) & (boxes[:, axis] <= limit[axis + 3])
    keep = torch.nonzero(keep).squeeze(1)
    return (boxes.index_select(0, keep), scores.index_select(0, keep),
            classes.index_select(0, keep) + class_offset)


def decode_heatmaps(maps: CenterMaps, config: CenterHeadConfig, voxel_size: tuple[float, ...],
                    point_range: tuple[float, ...], stride: int, score_threshold: float
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every group's kept boxes, concatenated in group order: boxes ``[M, 7]`` (``[M, 9]`` with velocity: x, y,
    z, l, w, h, yaw, vx, vy), scores ``[M]``, labels ``[M]`` (index into the config's class names, groups in
    order)."""
    boxes, scores, labels = [], [], []
    offset = 0
    for heatmap, regression, names in zip(maps.heatmaps, maps.regression, config.class_names_each_head):
        b, s, l = _decode_group(heatmap, regression, config, voxel_size, point_range, stride,
                                config.max_obj_per_sample, offset, score_threshold)
        boxes.append(b)
        scores.append(s)
        labels.append(l)
        offset += len(names)
    return torch.cat(boxes), torch.cat(scores), torch.cat(labels)



def decode_every_location(maps: CenterMaps, config: CenterHeadConfig, voxel_size: tuple[float, ...],
                          point_range: tuple[float, ...], stride: int
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The box of every location of every group, before any selection (for the stage-by-stage parity):
    boxes ``[G * H * W, 7 | 9]``, scores ``[G * H * W]`` (the group's best class), labels (that class)."""
    boxes, scores, labels = [], [], []
    offset = 0
    for heatmap, regression, names in zip(maps.heatmaps, maps.regression, config.class_names_each_head):
        num_classes, height, width = heatmap.shape[1:]
        locations = height * width
        best, label = heatmap[0].reshape(num_classes, locations).max(dim=0)
        location = torch.arange(locations, device=heatmap.device)
        ys = (location // width).to(heatmap.dtype)
        xs = (location - (location // width) * width).to(heatmap.dtype)
        values = regression[0].reshape(regression.shape[1], locations).t()
        parts = [((xs + values[:, 0]) * stride * voxel_size[0] + point_range[0])[:, None],
                 ((ys + values[:, 1]) * stride * voxel_size[1] + point_range[1])[:, None],
                 values[:, 2:3], torch.exp(values[:, 3:6]), torch.atan2(values[:, 7], values[:, 6])[:, None]]
        if "vel" in config.head_order:
            parts.append(values[:, 8:10])
        boxes.append(torch.cat(parts, dim=1))
        scores.append(best)
        labels.append(label + offset)
        offset += len(names)
    return torch.cat(boxes), torch.cat(scores), torch.cat(labels)
