"""SECOND's BEV backbone (OpenPCDet ``BaseBEVBackbone``): conv blocks at two strides, upsampled and concatenated."""

from __future__ import annotations

import torch
from torch import nn

from .config import SecondNeckConfig

__all__ = ["BaseBEVBackbone"]


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01)


class BaseBEVBackbone(nn.Module):
    """Module names and child indices as OpenPCDet (``blocks.i.1`` is the first conv after ``ZeroPad2d``).

    Args:
        x (Tensor[B, C_in, H, W]): BEV map.

    Returns:
        Tensor[B, sum(num_upsample_filters), H, W].
    """

    def __init__(self, config: SecondNeckConfig, in_channels: int):
        super().__init__()
        widths_in = [in_channels, *config.num_filters[:-1]]
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        for c_in, width, stride, depth, up_stride, up_width in zip(
                widths_in, config.num_filters, config.layer_strides, config.layer_nums, config.upsample_strides,
                config.num_upsample_filters):
            layers = [nn.ZeroPad2d(1), nn.Conv2d(c_in, width, 3, stride=stride, padding=0, bias=False), _bn(width),
                      nn.ReLU()]
            for _ in range(depth):
                layers += [nn.Conv2d(width, width, 3, padding=1, bias=False), _bn(width), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(width, up_width, up_stride, stride=up_stride, bias=False), _bn(up_width),
                nn.ReLU()))
        self.out_channels = sum(config.num_upsample_filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)
