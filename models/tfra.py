"""TFRA: triple feature refinement and aggregation (the paper's Sec. III-B-1).

Three branches refine the BEV map at three scales: geometric (stride 1), structural (stride 2) and semantic
(stride 4). Each branch is refined by an SC-Layer (two self-calibrated convolutions, 3x3 then 5x5, then a 1x1
layer) with a self-residual; a downward residual carries finer features into the coarser branch and an upward
residual (deconvolution) carries coarser features back; deconvolutions finally unify all three to stride 1.

The input, as we read it: the paper says "the three features after the SP Blocks are used as the input of the
next module". SECOND's SP blocks end in one BEV map (``conv_out`` at stride 8, height-compressed); the earlier
SP blocks are 3-D maps at strides 1, 2 and 4 of the voxel grid that no BEV neck of this family consumes, and
Fig. 2 draws one arrow from the BEV map into TFRA. So all three branches start from that one BEV map: the
geometric stem at its stride, the structural and semantic stems by strided convolutions from it; the "three
features" are those three stems.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import TFRANeckConfig
from .layers import conv_bn, conv_bn_relu, deconv_bn_relu

__all__ = ["SelfCalibratedConv", "SCLayer", "TFRA"]


class SelfCalibratedConv(nn.Module):
    """SCConv (Liu et al., CVPR 2020), as in SCNet's bottleneck.

    The channels split in two halves after 1x1 reductions. One half is a plain ``k x k`` conv (k1). The other
    is self-calibrated ("k3 mode": the k3 transform is gated): ``k4(k3(a) * sigmoid(a + up(k2(pool_r(a)))))``,
    where ``up`` is linear (bilinear) interpolation back to the input size.

    Args:
        x (Tensor[B, C_in, H, W]).

    Returns:
        Tensor[B, C_out, H, W].
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, pooling_rate: int):
        super().__init__()
        calibrated = out_channels // 2
        plain = out_channels - calibrated
        self.reduce_calibrated = conv_bn_relu(in_channels, calibrated, 1)
        self.reduce_plain = conv_bn_relu(in_channels, plain, 1)
        self.k1 = conv_bn(plain, plain, kernel_size)
        self.k2 = nn.Sequential(nn.AvgPool2d(pooling_rate, pooling_rate), *conv_bn(calibrated, calibrated,
                                                                                     kernel_size))
        self.k3 = conv_bn(calibrated, calibrated, kernel_size)
        self.k4 = conv_bn(calibrated, calibrated, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.reduce_calibrated(x)
        b = self.reduce_plain(x)
        context = F.interpolate(self.k2(a), size=a.shape[-2:], mode="bilinear", align_corners=False)
        a = torch.relu(self.k4(self.k3(a) * torch.sigmoid(a + context)))
        b = torch.relu(self.k1(b))
        return torch.cat([a, b], dim=1)


class SCLayer(nn.Module):
    """Two SCConvs (3x3, then 5x5 for a larger receptive field) and a 1x1 layer; shape-preserving."""

    def __init__(self, channels: int, kernels: tuple[int, int], pooling_rate: int):
        super().__init__()
        self.sc1 = SelfCalibratedConv(channels, channels, kernels[0], pooling_rate)
        self.sc2 = SelfCalibratedConv(channels, channels, kernels[1], pooling_rate)
        self.project = conv_bn_relu(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(self.sc2(self.sc1(x)))


class TFRA(nn.Module):
    """Args:
        x (Tensor[B, C_in, H, W]): the BEV map of the sparse backbone (H, W divisible by 4).

    Returns:
        (geometric, structural, semantic): three ``[B, unified_channels, H, W]`` maps.
    """

    def __init__(self, config: TFRANeckConfig, in_channels: int):
        super().__init__()
        geo, struct, sem = config.branch_channels
        unified = config.unified_channels
        self.stem_geometric = conv_bn_relu(in_channels, geo, 3)
        self.stem_structural = conv_bn_relu(geo, struct, 3, stride=2)
        self.stem_semantic = conv_bn_relu(struct, sem, 3, stride=2)
        self.refine_geometric = SCLayer(geo, config.kernels, config.pooling_rate)
        self.refine_structural = SCLayer(struct, config.kernels, config.pooling_rate)
        self.refine_semantic = SCLayer(sem, config.kernels, config.pooling_rate)
        self.down_geometric = conv_bn_relu(geo, struct, 3, stride=2)
        self.down_structural = conv_bn_relu(struct, sem, 3, stride=2)
        self.up_semantic = deconv_bn_relu(sem, struct, 2)
        self.up_structural = deconv_bn_relu(struct, geo, 2)
        self.unify_geometric = conv_bn_relu(geo, unified, 1)
        self.unify_structural = deconv_bn_relu(struct, unified, 2)
        self.unify_semantic = deconv_bn_relu(sem, unified, 4)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if x.shape[-2] % 4 or x.shape[-1] % 4:
            raise ValueError(f"TFRA needs a BEV map divisible by 4, got {tuple(x.shape[-2:])}")
        g0 = self.stem_geometric(x)
        s0 = self.stem_structural(g0)
        m0 = self.stem_semantic(s0)
        g = g0 + self.refine_geometric(g0)  # self-residual
        s = s0 + self.refine_structural(s0) + self.down_geometric(g)  # self- and downward residual
        m = m0 + self.refine_semantic(m0) + self.down_structural(s)
        s = s + self.up_semantic(m)  # upward residuals
        g = g + self.up_structural(s)
        return self.unify_geometric(g), self.unify_structural(s), self.unify_semantic(m)
