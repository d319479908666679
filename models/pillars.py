"""PointPillars' BEV encoder: the pillar feature net (OpenPCDet ``PillarVFE``'s layers) and the scatter of pillars
to the BEV grid (``PointPillarScatter``). The points' decorations are the voxelizer's
(:class:`tadp.models.voxelizer.PillarVoxelizer`): they have no parameters and depend only on the points."""

from __future__ import annotations

import torch
from torch import nn

from .config import PillarVFEConfig
from .layers import batch_norm_rows
from .ops.sparse import SparseConvTensor

__all__ = ["PFNLayer", "PillarVFE", "PointPillarScatter"]


class PFNLayer(nn.Module):
    """``linear -> BatchNorm1d -> ReLU`` on every slot, then the max over the pillar's slots (OpenPCDet names:
    ``linear``, ``norm``). A layer that is not the last one outputs half its width per slot, concatenated with
    the pillar's max, as OpenPCDet.

    Args:
        x (Tensor[V, P, C_in]).

    Returns:
        Tensor[V, 1, C_out] (last layer) or Tensor[V, P, C_out].
    """

    def __init__(self, in_channels: int, out_channels: int, use_norm: bool = True, last_layer: bool = False):
        super().__init__()
        self.last_layer = last_layer
        if not last_layer:
            out_channels //= 2
        self.linear = nn.Linear(in_channels, out_channels, bias=not use_norm)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01) if use_norm else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pillars, slots, _ = x.shape
        x = self.linear(x)
        channels = x.shape[2]
        if self.norm is not None:  # explicit sizes: an empty cloud has no pillars
            x = batch_norm_rows(self.norm, x.reshape(pillars * slots, channels)).reshape(pillars, slots, channels)
        x = torch.relu(x)
        x_max = x.amax(dim=1, keepdim=True)
        if self.last_layer:
            return x_max
        return torch.cat([x, x_max.expand(-1, slots, -1)], dim=2)


class PillarVFE(nn.Module):
    """The pillar feature net: ``pfn_layers`` (OpenPCDet's module and key names).

    Args:
        features (Tensor[V, P, F]): decorated points of each pillar (:class:`PillarVoxelizer`).

    Returns:
        Tensor[V, C]: one feature per pillar, ``C = num_filters[-1]``.
    """

    def __init__(self, config: PillarVFEConfig, in_features: int):
        super().__init__()
        widths = [in_features, *config.num_filters]
        self.pfn_layers = nn.ModuleList(
            PFNLayer(widths[i], widths[i + 1], config.use_norm, last_layer=i == len(widths) - 2)
            for i in range(len(widths) - 1))
        self.out_channels = widths[-1]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        for layer in self.pfn_layers:
            features = layer(features)
        return features.squeeze(1)


class PointPillarScatter(nn.Module):
    """Pillar features to the dense BEV map ``[B, C, ny, nx]``, zero where no pillar is (no parameters).

    Args:
        x (SparseConvTensor): pillar features ``[V, C]`` at sites ``(batch, 0, y, x)`` of a one-cell-high grid.
    """

    def __init__(self, num_bev_features: int):
        super().__init__()
        self.num_bev_features = num_bev_features

    def forward(self, x: SparseConvTensor) -> torch.Tensor:
        if x.spatial_shape[0] != 1 or x.features.shape[1] != self.num_bev_features:
            raise ValueError(f"pillars must be {self.num_bev_features} features on a one-cell-high grid, got "
                             f"{x.features.shape[1]} on {x.spatial_shape}")
        dense = x.dense()
        batch, channels, _, height, width = dense.shape
        return dense.view(batch, channels, height, width)
