"""spconv-compatible sparse convolution modules built on gathers and one GEMM."""

from __future__ import annotations

import math

import torch
from torch import nn

from ...layers import batch_norm_rows
from .index_maps import (ConvGeometry, IndexMap, conv_index_map, inverse_index_map,
                         submanifold_index_map)
from .tensor import SparseConvTensor

__all__ = ["SparseModule", "SparseSequential", "SubMConv3d", "SparseConv3d", "SparseInverseConv3d",
           "gather_gemm"]


def gather_gemm(features: torch.Tensor, neighbors: torch.Tensor, weight: torch.Tensor,
                bias: torch.Tensor | None = None) -> torch.Tensor:
    """The convolution arithmetic once the map is known.

    Args:
        features (Tensor[N, Cin]): input rows.
        neighbors (Tensor[M, K], int32 or int64): input row per output and tap; ``N`` reads a zero row.
        weight (Tensor[Cout, kz, ky, kx, Cin]): spconv 2.x layout, ``kz * ky * kx == K``.
        bias (Tensor[Cout] | None).

    Returns:
        Tensor[M, Cout]: ``out[m] = sum_k features[neighbors[m, k]] @ weight[:, k].T + bias``.
    """
    out_channels, in_channels = weight.shape[0], weight.shape[-1]
    num_out, volume = neighbors.shape
    padded = torch.cat([features, features.new_zeros(1, in_channels)], dim=0)
    columns = padded.index_select(0, neighbors.reshape(-1)).reshape(num_out, volume * in_channels)
    kernel = weight.permute(1, 2, 3, 4, 0).reshape(volume * in_channels, out_channels)
    out = columns @ kernel
    return out if bias is None else out + bias


class SparseModule(nn.Module):
    """Base class of modules that take and return a :class:`SparseConvTensor` (spconv's ``SparseModule``)."""


class SparseSequential(SparseModule):
    """``nn.Sequential`` for sparse tensors: sparse modules get the tensor, any other module its features.

    So ``SparseSequential(SubMConv3d(...), nn.BatchNorm1d(16), nn.ReLU())`` works as in spconv.
    """

    def __init__(self, *args, **kwargs):
        super().__init__()
        if len(args) == 1 and isinstance(args[0], dict):
            for name, module in args[0].items():
                self.add_module(name, module)
        else:
            for i, module in enumerate(args):
                self.add_module(str(i), module)
        for name, module in kwargs.items():
            self.add_module(name, module)

    def __len__(self) -> int:
        return len(self._modules)

    def __getitem__(self, index: int) -> nn.Module:
        return list(self._modules.values())[index]

    def forward(self, x):
        for module in self._modules.values():
            if isinstance(module, SparseModule) or not isinstance(x, SparseConvTensor):
                x = module(x)
            elif self.training and x.features.shape[0] == 0:
                continue  # BatchNorm cannot take batch statistics of nothing; spconv skips too
            else:
                x = x.replace_feature(_features_forward(module, x.features))
        return x


def _features_forward(module: nn.Module, features: torch.Tensor) -> torch.Tensor:
    """Apply a dense module to sparse features (BatchNorm1d in its traceable affine form)."""
    if isinstance(module, nn.BatchNorm1d):
        return batch_norm_rows(module, features)
    return module(features)


class _SparseConv3d(SparseModule):
    """Shared body of the three convolutions: parameters as spconv 2.x, the map from ``index_maps``."""

    subm = False
    inverse = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, stride=1, padding=0, dilation=1,
                 groups: int = 1, bias: bool = True, indice_key: str | None = None, algo=None,
                 fp32_accum=None, large_kernel_fast_algo: bool = False, name: str | None = None):
        # algo, fp32_accum and large_kernel_fast_algo choose spconv's CUDA kernels; they do not change results.
        super().__init__()
        if groups != 1:
            raise ValueError("grouped sparse convolution is not supported (spconv 2.x does not support it either)")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.geometry = ConvGeometry.of(kernel_size, stride, padding, dilation)
        if self.subm and self.geometry.stride != (1, 1, 1):
            raise ValueError(f"submanifold convolution has stride 1, got {self.geometry.stride}")
        self.indice_key = indice_key
        self.name = name
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.geometry.kernel_size, self.in_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    # spconv-style attribute names, so code that reads them keeps working.
    @property
    def kernel_size(self):
        return self.geometry.kernel_size

    @property
    def stride(self):
        return self.geometry.stride

    @property
    def padding(self):
        return self.geometry.padding

    @property
    def dilation(self):
        return self.geometry.dilation

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * self.geometry.volume
        bound = 1.0 / math.sqrt(fan_in)  # kaiming_uniform(a=sqrt(5)), as nn.Conv3d and spconv
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # spconv 1.x (and OpenPCDet checkpoints trained with it) saved weights as [kz, ky, kx, Cin, Cout].
        key = prefix + "weight"
        saved = state_dict.get(key)
        legacy = (*self.geometry.kernel_size, self.in_channels, self.out_channels)
        if saved is not None and tuple(saved.shape) == legacy and tuple(saved.shape) != tuple(self.weight.shape):
            state_dict[key] = saved.permute(4, 0, 1, 2, 3).contiguous()
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    def index_map(self, x: SparseConvTensor) -> IndexMap:
        """This layer's map for ``x``: reused, derived from the map under ``indice_key``, or built."""
        recorded = x.find_indice_pair(self.indice_key)
        if self.inverse:
            if recorded is None:
                raise KeyError(f"SparseInverseConv3d(indice_key={self.indice_key!r}) needs the map of the "
                               f"SparseConv3d recorded under that key; none is recorded")
            if recorded.geometry.kernel_size != self.geometry.kernel_size:
                raise ValueError(f"inverse kernel {self.geometry.kernel_size} differs from the recorded "
                                 f"{recorded.geometry.kernel_size} under {self.indice_key!r}")
            return inverse_index_map(recorded)
        if self.subm:
            if recorded is not None:
                # As spconv: kernel and dilation must agree; padding means nothing to a submanifold conv.
                same = (recorded.geometry.kernel_size == self.geometry.kernel_size
                        and recorded.geometry.dilation == self.geometry.dilation)
                if not recorded.subm or not same:
                    raise ValueError(f"indice_key {self.indice_key!r} is shared by convolutions of different "
                                     f"kind, kernel or dilation")
                return recorded
            built = submanifold_index_map(x.indices, x.spatial_shape, x.batch_size, self.geometry, x.site_tables,
                                          x.max_sites)
        else:
            if recorded is not None:
                raise ValueError(f"indice_key {self.indice_key!r} already exists in this sparse tensor "
                                 f"(only submanifold convolutions reuse maps)")
            built = conv_index_map(x.indices, x.spatial_shape, x.batch_size, self.geometry, x.site_tables, x.max_sites)
        if self.indice_key is not None:
            x.indice_dict[self.indice_key] = built
        return built

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} input channels, "
                             f"got {x.features.shape[1]}")
        index_map = self.index_map(x)
        features = gather_gemm(x.features, index_map.neighbors, self.weight, self.bias)
        if index_map.out_indices is x.indices:  # submanifold: the output sites are the input's
            tables, max_sites = x.site_tables, x.max_sites
        else:
            tables = [index_map.out_table] if index_map.out_table is not None else []
            max_sites = None
        return SparseConvTensor(features, index_map.out_indices, index_map.out_spatial_shape, x.batch_size,
                                x.indice_dict, tables, max_sites)

    def extra_repr(self) -> str:
        g = self.geometry
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={g.kernel_size}, stride={g.stride}, "
                f"padding={g.padding}, dilation={g.dilation}, bias={self.bias is not None}, "
                f"indice_key={self.indice_key!r}")


class SubMConv3d(_SparseConv3d):
    """Submanifold convolution: the output sites are the input sites (``padding`` is ignored, as in spconv)."""

    subm = True


class SparseConv3d(_SparseConv3d):
    """Regular sparse convolution: an output site wherever its window holds an active input."""


class SparseInverseConv3d(_SparseConv3d):
    """Inverse of the ``SparseConv3d`` recorded under ``indice_key``: back to that layer's input sites."""

    inverse = True

    def __init__(self, in_channels: int, out_channels: int, kernel_size, indice_key: str, bias: bool = True,
                 algo=None, fp32_accum=None, large_kernel_fast_algo: bool = False, name: str | None = None):
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key, algo=algo,
                         fp32_accum=fp32_accum, large_kernel_fast_algo=large_kernel_fast_algo, name=name)
