"""SECOND's sparse 3-D backbone (OpenPCDet ``VoxelBackBone8x``) and its height compression to a BEV map."""

from __future__ import annotations

from functools import partial

import torch
from torch import nn

from .config import SparseBackboneConfig
from .layers import batch_norm_rows
from .ops import sparse as spconv

__all__ = ["VoxelBackBone8x", "SparseBasicBlock", "HeightCompression", "height_compression", "sparse_shape"]


def _block(in_channels, out_channels, kernel_size, indice_key, stride=1, padding=0, kind="subm"):
    """conv -> BatchNorm1d -> ReLU, as OpenPCDet's ``post_act_block`` (same child indices, same keys)."""
    if kind == "subm":
        conv = spconv.SubMConv3d(in_channels, out_channels, kernel_size, bias=False, indice_key=indice_key)
    else:
        conv = spconv.SparseConv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                                   bias=False, indice_key=indice_key)
    return spconv.SparseSequential(conv, nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01), nn.ReLU())


class SparseBasicBlock(spconv.SparseModule):
    """OpenPCDet's residual block of ``VoxelResBackBone8x``: two submanifold 3x3x3 convs (with bias) sharing one
    ``indice_key``, each followed by BatchNorm1d, the input added before the last ReLU (names ``conv1``, ``bn1``,
    ``conv2``, ``bn2``)."""

    def __init__(self, channels: int, indice_key: str):
        super().__init__()
        bn = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=indice_key)
        self.bn1 = bn(channels)
        self.relu = nn.ReLU()
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=True, indice_key=indice_key)
        self.bn2 = bn(channels)

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        out = self.conv1(x)
        out = out.replace_feature(torch.relu(batch_norm_rows(self.bn1, out.features)))
        out = self.conv2(out)
        features = batch_norm_rows(self.bn2, out.features) + x.features
        return out.replace_feature(torch.relu(features))


def sparse_shape(grid_size: tuple[int, int, int]) -> list[int]:
    """Voxel grid ``(x, y, z)`` cells -> the sparse tensor's spatial shape ``[z + 1, y, x]``, as in OpenPCDet."""
    return [grid_size[2] + 1, grid_size[1], grid_size[0]]


class VoxelBackBone8x(spconv.SparseModule):
    """Submanifold and strided sparse convolutions alternated, stride 8 in (y, x), as OpenPCDet. With
    ``config.residual`` it is OpenPCDet's ``VoxelResBackBone8x``: each stage's two plain blocks (``conv1``'s one)
    are two :class:`SparseBasicBlock` s.

    Module names (``conv_input``, ``conv1``..``conv4``, ``conv_out``) and child indices are OpenPCDet's, so its
    ``backbone_3d.*`` state-dict entries load unchanged.

    Args:
        in_channels: point feature width (4: x, y, z, reflectance).
        grid_size: voxel grid (x, y, z) cells; the sparse shape is ``(z + 1, y, x)`` as in OpenPCDet.
    """

    def __init__(self, config: SparseBackboneConfig, in_channels: int, grid_size: tuple[int, int, int]):
        super().__init__()
        c1, c2, c3, c4 = config.channels
        self.sparse_shape = sparse_shape(grid_size)
        bn = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)
        self.conv_input = spconv.SparseSequential(
            spconv.SubMConv3d(in_channels, c1, 3, padding=1, bias=False, indice_key="subm1"), bn(c1), nn.ReLU())
        if config.residual:  # VoxelResBackBone8x
            def stage(width: int, level: int) -> list:
                return [SparseBasicBlock(width, f"res{level}"), SparseBasicBlock(width, f"res{level}")]
            self.conv1 = spconv.SparseSequential(*stage(c1, 1))
        else:
            def stage(width: int, level: int) -> list:
                return [_block(width, width, 3, f"subm{level}"), _block(width, width, 3, f"subm{level}")]
            self.conv1 = spconv.SparseSequential(_block(c1, c1, 3, "subm1"))
        self.conv2 = spconv.SparseSequential(
            _block(c1, c2, 3, "spconv2", stride=2, padding=1, kind="spconv"), *stage(c2, 2))
        self.conv3 = spconv.SparseSequential(
            _block(c2, c3, 3, "spconv3", stride=2, padding=1, kind="spconv"), *stage(c3, 3))
        self.conv4 = spconv.SparseSequential(
            _block(c3, c4, 3, "spconv4", stride=2, padding=(0, 1, 1), kind="spconv"), *stage(c4, 4))
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv3d(c4, config.out_channels, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False,
                                indice_key="spconv_down2"),
            bn(config.out_channels), nn.ReLU())
        depth = self.sparse_shape[0]
        depth = (depth + 2 - 3) // 2 + 1  # conv2: z padded
        depth = (depth + 2 - 3) // 2 + 1  # conv3: z padded
        depth = (depth - 3) // 2 + 1  # conv4: no z padding
        depth = (depth - 3) // 2 + 1  # conv_out: kernel 3 in z, stride 2
        if depth < 1:
            raise ValueError(f"grid depth {grid_size[2]} is too small for the backbone's z reductions")
        self.out_depth = depth  # 2 for KITTI's 41 z-cells
        self.bev_channels = config.out_channels * self.out_depth

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        """``x``: voxel features ``[V, C]`` at sites ``(batch, z, y, x)`` of ``sparse_shape``; returns conv_out."""
        x = self.conv_input(x)
        x = self.conv1(x)
        x = self.conv2(x)
        x = self.conv3(x)
        x = self.conv4(x)
        return self.conv_out(x)


def height_compression(x: spconv.SparseConvTensor) -> torch.Tensor:
    """OpenPCDet's ``HeightCompression``: ``[B, C, D, H, W]`` -> ``[B, C * D, H, W]`` (channel-major)."""
    dense = x.dense()
    batch, channels, depth, height, width = dense.shape
    return dense.view(batch, channels * depth, height, width)


class HeightCompression(nn.Module):
    """:func:`height_compression` as a module (OpenPCDet's ``map_to_bev_module``; no parameters). Being a module
    puts its scatter in the exporter's stack traces, so a profile counts it in the sparse backbone."""

    def forward(self, x: spconv.SparseConvTensor) -> torch.Tensor:
        return height_compression(x)
