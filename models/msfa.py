"""MSFA: multi-scale feature aggregation (the paper's Sec. III-B-2, Eq. 2).

For every ordered pair of levels (m, n), m != n, scale mapping gives

    M = P(x_n) * B(C(x_m)),    F = B(C(M + x_m))

(P: 3x3 average pooling, C: 1x1 conv, B: BatchNorm), and SFA fuses the six mapped features with per-pixel
softmax weights. The levels arrive unified to one size and width by TFRA's deconvolutions, so P keeps the size.
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import conv_bn

__all__ = ["MSFA"]


class MSFA(nn.Module):
    """Args:
        levels (sequence of Tensor[B, C, H, W]): the unified TFRA outputs.

    Returns:
        Tensor[B, C, H, W].
    """

    def __init__(self, channels: int, num_levels: int = 3):
        super().__init__()
        self.pairs = [(m, n) for m in range(num_levels) for n in range(num_levels) if m != n]
        self.pool = nn.AvgPool2d(3, stride=1, padding=1, count_include_pad=False)
        self.target_transform = nn.ModuleList(conv_bn(channels, channels, 1) for _ in range(num_levels))
        self.pair_transform = nn.ModuleList(conv_bn(channels, channels, 1) for _ in self.pairs)
        self.fusion_logit = nn.ModuleList(nn.Conv2d(channels, 1, 1) for _ in self.pairs)

    def forward(self, levels) -> torch.Tensor:
        targets = [transform(x) for transform, x in zip(self.target_transform, levels)]
        pooled = [self.pool(x) for x in levels]
        mapped = [transform(pooled[n] * targets[m] + levels[m])
                  for (m, n), transform in zip(self.pairs, self.pair_transform)]
        weights = torch.softmax(torch.cat([logit(f) for logit, f in zip(self.fusion_logit, mapped)], dim=1), dim=1)
        return sum(weights[:, i:i + 1] * f for i, f in enumerate(mapped))
