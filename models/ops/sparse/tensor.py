"""The sparse tensor: voxel features with their integer coordinates."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["SparseConvTensor"]


@dataclass
class SparseConvTensor:
    """Features of the active sites of a 3-D grid, as ``spconv.pytorch.SparseConvTensor`` (2.x).

    Args:
        features (Tensor[N, C]): one row per active site.
        indices (Tensor[N, 4], int32): ``(batch, z, y, x)`` of each row, every site unique.
        spatial_shape (sequence of 3 ints): grid size ``(D, H, W)`` along ``(z, y, x)``.
        batch_size (int): number of samples the batch index ranges over.
        indice_dict (dict): index maps recorded under ``indice_key`` by earlier layers; shared, not copied,
            by :meth:`replace_feature`, so later layers (submanifold reuse, inverse convs) find them.
        site_tables (list): row-lookup tables of these sites (``index_maps.SiteTable``), built once and shared
            by every convolution that reads these sites.
        max_sites (int | None): a bound on N the caller guarantees (a voxelizer's cap times the batch). It lets
            the tables of these sites use narrower integers (``index_maps.build_site_table``); more sites than
            that is an error. Not carried to the outputs of a strided convolution, which can have more sites.
    """

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: list[int]
    batch_size: int
    indice_dict: dict = field(default_factory=dict)
    site_tables: list = field(default_factory=list)
    max_sites: int | None = None

    def __post_init__(self) -> None:
        self.spatial_shape = [int(s) for s in self.spatial_shape]
        if len(self.spatial_shape) != 3:
            raise ValueError(f"spatial_shape must have 3 entries (D, H, W), got {self.spatial_shape}")
        if self.features.ndim != 2:
            raise ValueError(f"features must be [N, C], got shape {tuple(self.features.shape)}")
        if self.indices.ndim != 2 or self.indices.shape[1] != 4:
            raise ValueError(f"indices must be [N, 4] (batch, z, y, x), got shape {tuple(self.indices.shape)}")
        if self.indices.dtype != torch.int32:
            raise TypeError(f"indices must be int32 as in spconv, got {self.indices.dtype}")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        self.batch_size = int(self.batch_size)
        num_sites = self.indices.shape[0]
        # A traced size (export) is bounded by the graph that made it (the voxelizer's cap), not checked here.
        if self.max_sites is not None and isinstance(num_sites, int) and num_sites > self.max_sites:
            raise ValueError(f"{num_sites} sites, more than max_sites={self.max_sites}")

    def replace_feature(self, features: torch.Tensor) -> "SparseConvTensor":
        """The same sites (and recorded index maps) with new features ``[N, C']``."""
        return SparseConvTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict,
                                self.site_tables, self.max_sites)

    def find_indice_pair(self, key: str | None):
        """The index map recorded under ``key``, or None (spconv's name for the lookup)."""
        return None if key is None else self.indice_dict.get(key)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """The dense grid, ``[B, C, D, H, W]`` (or ``[B, D, H, W, C]``); inactive sites are zero.

        ``dense().view(B, C * D, H, W)`` is OpenPCDet's BEV map, channel order included.
        """
        depth, height, width = self.spatial_shape
        channels = self.features.shape[1]
        idx = self.indices.long()
        flat = ((idx[:, 0] * depth + idx[:, 1]) * height + idx[:, 2]) * width + idx[:, 3]
        cells = self.batch_size * depth * height * width
        if not channels_first:
            grid = self.features.new_zeros(cells, channels)
            # Sites are unique, so a plain scatter (no accumulation) is exact and exports as one ScatterND.
            grid = grid.index_put((flat,), self.features)
            return grid.view(self.batch_size, depth, height, width, channels)
        # Channel-major from the start: each channel's row gets the sites' values (one ScatterElements over
        # [C, sites] indices), so the grid is never transposed whole. The transpose of a [sites, C]-laid-out grid
        # was the paper preset's largest data movement: 9M values, 53 ms in OpenVINO and 20 ms in onnxruntime on
        # one thread, against 12 and 15 ms this way (same values, bit for bit).
        grid = self.features.new_zeros(channels, cells)
        grid = grid.scatter(1, flat[None, :].expand(channels, flat.shape[0]), self.features.t())
        if self.batch_size == 1:
            return grid.view(1, channels, depth, height, width)
        return grid.view(channels, self.batch_size, depth, height, width).transpose(0, 1).contiguous()

    def __add__(self, other: "SparseConvTensor | torch.Tensor") -> "SparseConvTensor":
        other_features = other.features if isinstance(other, SparseConvTensor) else other
        return self.replace_feature(self.features + other_features)

    def __repr__(self) -> str:
        return (f"SparseConvTensor(features={tuple(self.features.shape)}, spatial_shape={self.spatial_shape}, "
                f"batch_size={self.batch_size})")
