"""Small conv building blocks shared by the neck and head."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["conv_bn", "conv_bn_relu", "deconv_bn_relu", "batch_norm_rows"]


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01)


def conv_bn(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    """Conv (same padding, no bias) -> BatchNorm."""
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, kernel_size, stride, kernel_size // 2, bias=False),
                         _bn(out_channels))


def conv_bn_relu(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(*conv_bn(in_channels, out_channels, kernel_size, stride), nn.ReLU())


def deconv_bn_relu(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    """Transposed conv with kernel = stride: upsamples by ``stride`` exactly."""
    return nn.Sequential(nn.ConvTranspose2d(in_channels, out_channels, stride, stride, bias=False),
                         _bn(out_channels), nn.ReLU())


def batch_norm_rows(module: nn.BatchNorm1d, rows: torch.Tensor) -> torch.Tensor:
    """``module(rows)`` for rows ``[N, C]`` whose count depends on the data (voxels, pillar slots). In eval mode
    it is written as its affine form: the same arithmetic, without the empty-batch check that cannot be traced."""
    if not module.training and module.track_running_stats:
        scale = torch.rsqrt(module.running_var + module.eps)
        if module.weight is not None:
            scale = scale * module.weight
        shift = -module.running_mean * scale
        if module.bias is not None:
            shift = shift + module.bias
        return rows * scale + shift
    return module(rows)


def log_sigmoid(x: torch.Tensor) -> torch.Tensor:
    """``log(sigmoid(x))`` as ``min(x, 0) - log1p(exp(-|x|))``: within a few float32 ulps over the whole range,
    in every runtime.

    ``F.logsigmoid`` exports as ``Log(Sigmoid(x))``, and onnxruntime's Sigmoid is off by up to 5x (relative)
    below x = -15 (measured: 1.6e-7 absolute against 3e-8 at x = -17.75), so its log is off by up to 1.6: through
    TADH's geometric-mean class probability that put 1.9e-4 into a probability on a real frame."""
    return torch.clamp(x, max=0.0) - torch.log1p(torch.exp(-torch.abs(x)))

