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
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["deform_conv2d", "deform_conv2d_at", "DeformConv2d"]


def _pair(value, name: str) -> tuple[int, int]:
    if isinstance(value, int):
        return (value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 2:
        raise ValueError(f"{name} must be an int or 2 ints, got {value}")
    return value  # type: ignore[return-value]


@dataclass(frozen=True)
class _Geometry:
    batch: int
    in_channels: int
    height: int
    width: int
    out_channels: int
    group_channels: int
    groups: int
    offset_groups: int
    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    out_size: tuple[int, int]

    @property
    def taps(self) -> int:
        return self.kernel[0] * self.kernel[1]


def _geometry(input: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor, stride, padding, dilation,
              mask: torch.Tensor | None) -> _Geometry:
    """Sizes of one deformable convolution, every input's shape checked against them."""
    stride_h, stride_w = _pair(stride, "stride")
    pad_h, pad_w = _pair(padding, "padding")
    dil_h, dil_w = _pair(dilation, "dilation")
    batch, in_channels, height, width = input.shape
    out_channels, group_channels, kernel_h, kernel_w = weight.shape
    taps = kernel_h * kernel_w
    if in_channels % group_channels:
        raise ValueError(f"input has {in_channels} channels, not a multiple of the weight's {group_channels}")
    out_h = (height + 2 * pad_h - dil_h * (kernel_h - 1) - 1) // stride_h + 1
    out_w = (width + 2 * pad_w - dil_w * (kernel_w - 1) - 1) // stride_w + 1
    if offset.shape[1] % (2 * taps) or offset.shape[-2:] != (out_h, out_w):
        raise ValueError(f"offset must be [B, 2 * G * {taps}, {out_h}, {out_w}], got {tuple(offset.shape)}")
    offset_groups = offset.shape[1] // (2 * taps)
    if in_channels % offset_groups:
        raise ValueError(f"{in_channels} input channels do not split into {offset_groups} offset groups")
    if mask is not None and tuple(mask.shape[1:]) != (offset_groups * taps, out_h, out_w):
        raise ValueError(f"mask must be [B, {offset_groups * taps}, {out_h}, {out_w}], got {tuple(mask.shape)}")
    return _Geometry(batch, in_channels, height, width, out_channels, group_channels,
                     in_channels // group_channels, offset_groups, (kernel_h, kernel_w), (stride_h, stride_w),
                     (pad_h, pad_w), (dil_h, dil_w), (out_h, out_w))


def _tap_positions(g: _Geometry, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(y, x)`` of every tap relative to its output's top-left input pixel, ``[K]`` each (tap-major rows)."""
    kernel_h, kernel_w = g.kernel
    tap_y = (torch.arange(kernel_h, device=device, dtype=dtype) * g.dilation[0]).repeat_interleave(kernel_w)
    tap_x = (torch.arange(kernel_w, device=device, dtype=dtype) * g.dilation[1]).repeat(kernel_h)
    return tap_y, tap_x


def _sample(input: torch.Tensor, sample_y: torch.Tensor, sample_x: torch.Tensor, g: _Geometry) -> torch.Tensor:
    """Bilinear samples, zero outside the map: ``input [B, Cin, H, W]`` at the pixel positions ``sample_y,
    sample_x [B * G, K * P, Q]`` -> ``[B * G, Cin / G, K * P, Q]`` (G: offset groups)."""
    # Pixel p -> normalised (2p + 1) / size - 1 is the inverse of grid_sample's align_corners=False mapping.
    grid = torch.stack([(2 * sample_x + 1) / g.width - 1, (2 * sample_y + 1) / g.height - 1], dim=-1)
    grouped = input.reshape(input.shape[0] * g.offset_groups, g.in_channels // g.offset_groups, g.height, g.width)
    return F.grid_sample(grouped, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _combine(columns: torch.Tensor, weight: torch.Tensor, g: _Geometry) -> torch.Tensor:
    """``columns [B, Cin * K, P]`` (channel-major, then tap) -> ``[B, Cout, P]``: one GEMM per channel group."""
    batch, _, positions = columns.shape
    kernel = weight.reshape(g.groups, g.out_channels // g.groups, g.group_channels * g.taps)
    out = torch.matmul(kernel, columns.reshape(batch, g.groups, g.group_channels * g.taps, positions))
    return out.reshape(batch, g.out_channels, positions)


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
    g = _geometry(input, offset, weight, stride, padding, dilation, mask)
    batch, taps, (out_h, out_w) = g.batch, g.taps, g.out_size
    dtype, device = input.dtype, input.device
    tap_y, tap_x = _tap_positions(g, dtype, device)
    base_y = tap_y[:, None, None] + (torch.arange(out_h, device=device, dtype=dtype) * g.stride[0]
                                     - g.padding[0])[:, None]
    base_x = tap_x[:, None, None] + (torch.arange(out_w, device=device, dtype=dtype) * g.stride[1] - g.padding[1])
    offset = offset.reshape(batch, g.offset_groups, taps, 2, out_h, out_w)
    sample_y = base_y + offset[:, :, :, 0]  # [B, G, K, Ho, Wo], input pixels
    sample_x = base_x + offset[:, :, :, 1]
    shape = (batch * g.offset_groups, taps * out_h, out_w)
    sampled = _sample(input, sample_y.reshape(shape), sample_x.reshape(shape), g)
    sampled = sampled.reshape(batch, g.offset_groups, g.in_channels // g.offset_groups, taps, out_h, out_w)
    if mask is not None:
        sampled = sampled * mask.reshape(batch, g.offset_groups, 1, taps, out_h, out_w)
    out = _combine(sampled.reshape(batch, g.in_channels * taps, out_h * out_w), weight, g)
    out = out.reshape(batch, g.out_channels, out_h, out_w)
    return out if bias is None else out + bias[:, None, None]


def deform_conv2d_at(input: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor, locations: torch.Tensor,
                     bias: torch.Tensor | None = None, stride=1, padding=0, dilation=1,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`deform_conv2d` of a batch of one, evaluated only at some output locations.

    A detector decodes a few hundred of its 35,200 locations; sampling the other 99 % is the cost of a dense
    deformable convolution that decoding never reads. Each output is the same samples and the same weights;
    only the GEMM's summation order may differ (float rounding).

    Args:
        input, offset, weight, bias, stride, padding, dilation, mask: as :func:`deform_conv2d`, batch 1.
        locations (Tensor[K], int64): flat output locations ``ho * Wo + wo``, in any order, repeats allowed.

    Returns:
        Tensor[K, Cout]: ``deform_conv2d(...)[0, :, ho, wo]`` for each location.
    """
    g = _geometry(input, offset, weight, stride, padding, dilation, mask)
    if g.batch != 1:
        raise ValueError(f"deform_conv2d_at takes a batch of one, got {g.batch}")
    taps, (out_h, out_w) = g.taps, g.out_size
    dtype, device = input.dtype, input.device
    row = locations // out_w
    column = locations - row * out_w
    tap_y, tap_x = _tap_positions(g, dtype, device)
    base_y = tap_y[:, None] + (row.to(dtype) * g.stride[0] - g.padding[0])  # [K taps, locations]
    base_x = tap_x[:, None] + (column.to(dtype) * g.stride[1] - g.padding[1])
    offset = offset.reshape(g.offset_groups, taps, 2, out_h * out_w).index_select(3, locations)
    shape = (g.offset_groups, taps * locations.shape[0], 1)
    sampled = _sample(input, (base_y + offset[:, :, 0]).reshape(shape), (base_x + offset[:, :, 1]).reshape(shape), g)
    sampled = sampled.reshape(g.offset_groups, g.in_channels // g.offset_groups, taps, locations.shape[0])
    if mask is not None:
        at = mask.reshape(g.offset_groups, taps, out_h * out_w).index_select(2, locations)
        sampled = sampled * at[:, None]
    out = _combine(sampled.reshape(1, g.in_channels * taps, locations.shape[0]), weight, g)[0].t()
    return out if bias is None else out + bias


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

    def at(self, input: torch.Tensor, offset: torch.Tensor, locations: torch.Tensor,
           mask: torch.Tensor | None = None) -> torch.Tensor:
        """``forward`` of a batch of one at the flat output ``locations [K]`` only -> ``[K, Cout]``
        (:func:`deform_conv2d_at`)."""
        return deform_conv2d_at(input, offset, self.weight, locations, self.bias, self.stride, self.padding,
                                self.dilation, mask)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
                f"bias={self.bias is not None}")
