"""TADP's BEV neck: TFRA then MSFA; also hands the geometric branch to the head for height attention."""

from __future__ import annotations

import torch
from torch import nn

from .config import TFRANeckConfig
from .msfa import MSFA
from .tfra import TFRA

__all__ = ["TADPNeck"]


class TADPNeck(nn.Module):
    """Args:
        x (Tensor[B, C_in, H, W]): BEV map.

    Returns:
        (features, geometric): fused ``[B, C_u, H, W]`` and the geometric branch ``[B, C_u, H, W]``.
    """

    def __init__(self, config: TFRANeckConfig, in_channels: int):
        super().__init__()
        self.tfra = TFRA(config, in_channels)
        self.msfa = MSFA(config.unified_channels)
        self.out_channels = config.unified_channels
        self.geometric_channels = config.unified_channels

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        levels = self.tfra(x)
        return self.msfa(levels), levels[0]
