"""Sparse convolution as gathered dense ops: a drop-in for the part of ``spconv.pytorch`` (2.x) that
SECOND-family backbones use. Swap ``import spconv.pytorch as spconv`` for
``from tadp.models.ops import sparse as spconv`` and the backbone runs, and exports, without spconv."""

from .conv import (SparseConv3d, SparseInverseConv3d, SparseModule, SparseSequential, SubMConv3d,
                   gather_gemm)
from .index_maps import (ConvGeometry, IndexMap, conv_index_map, inverse_index_map,
                         submanifold_index_map)
from .tensor import SparseConvTensor

__all__ = [
    "SparseConvTensor", "SparseModule", "SparseSequential", "SubMConv3d", "SparseConv3d",
    "SparseInverseConv3d", "gather_gemm", "ConvGeometry", "IndexMap", "submanifold_index_map",
    "conv_index_map", "inverse_index_map",
]
