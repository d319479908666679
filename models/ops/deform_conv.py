"""Deformable convolution (v1, and modulated v2) as ``grid_sample`` plus one GEMM.

Same module API and semantics as ``torchvision.ops.DeformConv2d`` (torchvision itself cannot be installed
beside the CPU torch): tap ``(i, j)`` of output ``(ho, wo)`` samples the input bilinearly at

    y = ho * stride_h - pad_h + i * dilation_h + offset_y,    x = wo * stride_w - pad_w + j * dilation_w + offset_x

with offsets laid out ``(dy, dx)`` per tap and zero outside the map. ``grid_sample`` with ``padding_mode="zeros"``
treats out-of-map corners exactly as that definition does; ``align_corners=False`` is used because it is about
5x faster in onnxruntime, with the pixel -> [-1, 1] normalisation matched to it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["deform_conv2d", "DeformConv2d"]


def _pair(value, name: str) -> tuple[int, int]:
    if isinstance(value, int):
        return (value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 2:
        raise ValueError(f"{name} must be an int or 2 ints, got {value}")
    return value  # type: ignore[return-value]


def deform_conv2d(input: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor,
                  bias: torch.Tensor | None = None, stride=1, padding=0, dilation=1,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Deformable 2-D convolution.

    Args:
        input (Tensor[B, Cin, H, W]).
        offset (Tensor[B, 2 * G * kh * kw, Ho, Wo]): ``(dy, dx)`` per offset group ``G`` and tap, tap-major
            within a group (torchvision's layout).
        weight (Tensor[Cout, Cin / groups, kh, kw]).
        bias (Tensor[Cout] | None).
        mask (Tensor[B, G * kh * kw, Ho, Wo] | None): modulation of each sample (v2); None for v1.

    Returns:
        Tensor[B, Cout, Ho, Wo].
    """
    stride_h, stride_w = _pair(stride, "stride")
    pad_h, pad_w = _pair(padding, "padding")
    dil_h, dil_w = _pair(dilation, "dilation")
    batch, in_channels, height, width = input.shape
    out_channels, group_channels, kernel_h, kernel_w = weight.shape
    taps = kernel_h * kernel_w
    if in_channels % group_channels:
        raise ValueError(f"input has {in_channels} channels, not a multiple of the weight's {group_channels}")
    groups = in_channels // group_channels
    out_h = (height + 2 * pad_h - dil_h * (kernel_h - 1) - 1) // stride_h + 1
    out_w = (width + 2 * pad_w - dil_w * (kernel_w - 1) - 1) // stride_w + 1
    if offset.shape[1] % (2 * taps) or offset.shape[-2:] != (out_h, out_w):
        raise ValueError(f"offset must be [B, 2 * G * {taps}, {out_h}, {out_w}], got {tuple(offset.shape)}")
    offset_groups = offset.shape[1] // (2 * taps)
    if in_channels % offset_groups:
        raise ValueError(f"{in_channels} input channels do not split into {offset_groups} offset groups")
    if mask is not None and tuple(mask.shape[1:]) != (offset_groups * taps, out_h, out_w):
        raise ValueError(f"mask must be [B, {offset_groups * taps}, {out_h}, {out_w}], got {tuple(mask.shape)}")

    dtype, device = input.dtype, input.device
    tap_y = (torch.arange(kernel_h, device=device, dtype=dtype) * dil_h).repeat_interleave(kernel_w)
    tap_x = (torch.arange(kernel_w, device=device, dtype=dtype) * dil_w).repeat(kernel_h)
    base_y = tap_y[:, None, None] + (torch.arange(out_h, device=device, dtype=dtype) * stride_h - pad_h)[:, None]
    base_x = tap_x[:, None, None] + (torch.arange(out_w, device=device, dtype=dtype) * stride_w - pad_w)
    offset = offset.reshape(batch, offset_groups, taps, 2, out_h, out_w)
    sample_y = base_y + offset[:, :, :, 0]  # [B, G, K, Ho, Wo], input pixels
    sample_x = base_x + offset[:, :, :, 1]
    # Pixel p -> normalised (2p + 1) / size - 1 is the inverse of grid_sample's align_corners=False mapping.
    grid = torch.stack([(2 * sample_x + 1) / width - 1, (2 * sample_y + 1) / height - 1], dim=-1)
    grid = grid.reshape(batch * offset_groups, taps * out_h, out_w, 2)
    sampled = F.grid_sample(input.reshape(batch * offset_groups, in_channels // offset_groups, height, width),
                            grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    sampled = sampled.reshape(batch, offset_groups, in_channels // offset_groups, taps, out_h, out_w)
    if mask is not None:
        sampled = sampled * mask.reshape(batch, offset_groups, 1, taps, out_h, out_w)
    columns = sampled.reshape(batch, groups, group_channels * taps, out_h * out_w)
    kernel = weight.reshape(groups, out_channels // groups, group_channels * taps)
    out = torch.matmul(kernel, columns).reshape(batch, out_channels, out_h, out_w)
    return out if bias is None else out + bias[:, None, None]


class DeformConv2d(nn.Module):
    """``torchvision.ops.DeformConv2d``: ``forward(input, offset, mask=None)``; parameters ``weight
    [Cout, Cin / groups, kh, kw]`` and ``bias [Cout]`` under the same names, so its state dicts load."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, padding=0, dilation=1,
                 groups: int = 1, bias: bool = True):
        super().__init__()
        if in_channels % groups or out_channels % groups:
            raise ValueError(f"channels {in_channels} -> {out_channels} do not split into {groups} groups")
        self.in_channels, self.out_channels, self.groups = in_channels, out_channels, groups
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = _pair(stride, "stride")
        self.padding = _pair(padding, "padding")
        self.dilation = _pair(dilation, "dilation")
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, *self.kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.weight[0].numel()
            nn.init.uniform_(self.bias, -1 / math.sqrt(fan_in), 1 / math.sqrt(fan_in))

    def forward(self, input: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return deform_conv2d(input, offset, self.weight, self.bias, self.stride, self.padding, self.dilation, mask)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"bias={self.bias is not None}")
