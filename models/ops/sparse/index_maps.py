"""Index maps ("rulebooks") of sparse convolutions, built from integer coordinates alone.

A map says, for every output site and kernel tap, which input row feeds it. It is computed apart from the
convolution's arithmetic (``gather_gemm``) so that an exporter can place the map construction where it is
cheapest, and it uses only operations that ``torch.onnx.export`` (dynamo, opset 18) turns into standard ONNX:
no sort, no Unique, no searchsorted, no data-dependent Python control flow.

Two constructions carry everything:

* a **site table** answers "which row holds site (b, z, y, x)?" with two gathers: a dense per-column table over
  the bird's-eye grid (B x H x W cells, a few MB even at 1600 x 1408) gives a compact column id, and a
  ``[columns + 1, D]`` table gives the row. A full-resolution dense table (B x D x H x W, 92M cells for KITTI)
  would cost ~100 ms of memset alone; the column tables cost a few.
* **output sites** of a strided or padded convolution are marked in a ``uint8`` occupancy grid at the output
  resolution and read back with NonZero, which yields them unique and sorted by (b, z, y, x).

Coordinates are kept non-negative before any ``//`` or ``%`` (the exporter's integer-division pitfalls).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "ConvGeometry",
    "IndexMap",
    "SiteTable",
    "build_site_table",
    "lookup_sites",
    "kernel_offsets",
    "submanifold_index_map",
    "conv_index_map",
    "inverse_index_map",
]

Triple = tuple[int, int, int]


def _triple(value: int | tuple[int, ...] | list[int], name: str) -> Triple:
    if isinstance(value, int):
        return (value, value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 3:
        raise ValueError(f"{name} must be an int or 3 ints (z, y, x), got {value}")
    return value  # type: ignore[return-value]


@dataclass(frozen=True)
class ConvGeometry:
    """Kernel size, stride, padding and dilation per axis ``(z, y, x)``, as spconv takes them."""

    kernel_size: Triple
    stride: Triple = (1, 1, 1)
    padding: Triple = (0, 0, 0)
    dilation: Triple = (1, 1, 1)

    @classmethod
    def of(cls, kernel_size, stride=1, padding=0, dilation=1) -> "ConvGeometry":
        geometry = cls(_triple(kernel_size, "kernel_size"), _triple(stride, "stride"),
                       _triple(padding, "padding"), _triple(dilation, "dilation"))
        for name in ("kernel_size", "stride", "dilation"):
            if min(getattr(geometry, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(geometry, name)}")
        if min(geometry.padding) < 0:
            raise ValueError(f"padding must be >= 0, got {geometry.padding}")
        return geometry

    @property
    def volume(self) -> int:
        kz, ky, kx = self.kernel_size
        return kz * ky * kx

    def output_shape(self, spatial_shape: list[int]) -> list[int]:
        """spconv's ``get_conv_output_size``: ``(n + 2p - d(k - 1) - 1) // s + 1`` per axis."""
        shape = [(n + 2 * p - d * (k - 1) - 1) // s + 1 for n, k, s, p, d in
                 zip(spatial_shape, self.kernel_size, self.stride, self.padding, self.dilation)]
        if min(shape) < 1:
            raise ValueError(f"convolution {self} leaves no output for spatial shape {spatial_shape}")
        return shape


@dataclass
class IndexMap:
    """Which input row feeds each output site through each kernel tap.

    Attributes:
        out_indices (Tensor[M, 4], int32): output sites ``(batch, z, y, x)``.
        out_spatial_shape (list[int]): output grid ``(D, H, W)``.
        neighbors (Tensor[M, K], int64): input row feeding output ``m`` through tap ``k``; ``N`` (the number of
            input rows) where there is none, so a gather from the features padded with one zero row reads zero.
            Taps run z-outer, x-inner, as spconv's weight ``[Cout, kz, ky, kx, Cin]``.
        in_indices (Tensor[N, 4], int32) and in_spatial_shape: the input sites, kept for the inverse convolution.
        geometry (ConvGeometry): the convolution that made the map.
        subm (bool): whether it is a submanifold map (outputs are the inputs).
    """

    out_indices: torch.Tensor
    out_spatial_shape: list[int]
    neighbors: torch.Tensor
    in_indices: torch.Tensor
    in_spatial_shape: list[int]
    geometry: ConvGeometry
    subm: bool


@dataclass
class SiteTable:
    """Row lookup for a set of unique sites (see the module docstring).

    Attributes:
        column_of_cell (Tensor[B * H * W], int64): compact column id of each bird's-eye cell; the id of an extra,
            empty column for unoccupied cells.
        row_of_column_z (Tensor[(C + 1) * D], int64): row of site (column, z); ``N`` where there is none.
        spatial_shape (list[int]): ``(D, H, W)``; batch_size (int).
    """

    column_of_cell: torch.Tensor
    row_of_column_z: torch.Tensor
    empty_column: torch.Tensor
    spatial_shape: list[int]
    batch_size: int


def kernel_offsets(kernel_size: Triple) -> torch.Tensor:
    """Tap positions ``[K, 3]`` (kz, ky, kx), z-outer and x-inner as in spconv's weight layout."""
    kz, ky, kx = kernel_size
    grid = torch.meshgrid(torch.arange(kz), torch.arange(ky), torch.arange(kx), indexing="ij")
    return torch.stack(grid, dim=-1).reshape(-1, 3)


def build_site_table(indices: torch.Tensor, spatial_shape: list[int], batch_size: int) -> SiteTable:
    """The lookup table of the sites ``indices [N, 4]`` (int32, unique) in a ``(D, H, W)`` grid."""
    depth, height, width = spatial_shape
    idx = indices.long()
    num_sites = idx.shape[0]
    cell = (idx[:, 0] * height + idx[:, 2]) * width + idx[:, 3]
    num_cells = batch_size * height * width
    occupied = torch.zeros(num_cells, dtype=torch.uint8, device=idx.device)
    occupied = occupied.index_put((cell,), torch.ones_like(cell, dtype=torch.uint8))
    columns = torch.nonzero(occupied).squeeze(1)  # occupied cells, sorted
    num_columns = columns.shape[0]
    empty_column = torch.zeros((), dtype=torch.long, device=idx.device) + num_columns
    column_of_cell = torch.zeros(num_cells, dtype=torch.long, device=idx.device) + empty_column
    column_of_cell = column_of_cell.index_put((columns,), torch.arange(num_columns, device=idx.device))
    slot = column_of_cell[cell] * depth + idx[:, 1]
    row_of_column_z = torch.zeros((num_columns + 1) * depth, dtype=torch.long, device=idx.device) + num_sites
    row_of_column_z = row_of_column_z.index_put((slot,), torch.arange(num_sites, device=idx.device))
    return SiteTable(column_of_cell, row_of_column_z, empty_column, list(spatial_shape), batch_size)


def lookup_sites(table: SiteTable, batch: torch.Tensor, zyx: torch.Tensor) -> torch.Tensor:
    """Rows of the sites ``(batch [...], zyx [..., 3])``; ``N`` for sites that are absent or outside the grid."""
    depth, height, width = table.spatial_shape
    upper = torch.tensor([depth, height, width], device=zyx.device)
    inside = ((zyx >= 0) & (zyx < upper)).all(dim=-1).long()
    # Clamp first so every index below is in range; sites outside are then sent to the empty column.
    zyx = torch.minimum(torch.clamp(zyx, min=0), upper - 1)
    cell = (batch * height + zyx[..., 1]) * width + zyx[..., 2]
    column = table.column_of_cell[cell]
    column = column * inside + table.empty_column * (1 - inside)
    return table.row_of_column_z[column * depth + zyx[..., 0]]


def submanifold_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                          geometry: ConvGeometry) -> IndexMap:
    """Submanifold map: outputs are the input sites; tap ``k`` reads the site at ``(k - ks // 2) * dilation``."""
    if any(k % 2 == 0 for k in geometry.kernel_size):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {geometry.kernel_size}")
    idx = indices.long()
    dilation = torch.tensor(geometry.dilation)
    centre = torch.tensor([k // 2 for k in geometry.kernel_size])
    shift = (kernel_offsets(geometry.kernel_size) - centre) * dilation  # [K, 3]
    table = build_site_table(indices, spatial_shape, batch_size)
    neighbors = lookup_sites(table, idx[:, None, 0], idx[:, None, 1:] + shift.to(idx.device))
    return IndexMap(indices, list(spatial_shape), neighbors, indices, list(spatial_shape), geometry, subm=True)


def _decompose(keys: torch.Tensor, batch_size: int, shape: list[int]) -> torch.Tensor:
    """Flat non-negative keys ``((b * D + z) * H + y) * W + x`` back to ``[M, 4]`` int32 sites."""
    depth, height, width = shape
    x = keys - (keys // width) * width
    rest = keys // width
    y = rest - (rest // height) * height
    rest = rest // height
    z = rest - (rest // depth) * depth
    b = rest // depth
    return torch.stack([b, z, y, x], dim=1).int()


def conv_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                   geometry: ConvGeometry) -> IndexMap:
    """Map of a regular (strided, padded) sparse convolution.

    Output ``o`` reads input ``i = o * stride - padding + k * dilation`` through tap ``k``, so the output sites
    are every ``o`` with at least one active input in its window, exactly spconv's set.
    """
    idx = indices.long()
    out_shape = geometry.output_shape(spatial_shape)
    stride = torch.tensor(geometry.stride, device=idx.device)
    padding = torch.tensor(geometry.padding, device=idx.device)
    dilation = torch.tensor(geometry.dilation, device=idx.device)
    out_upper = torch.tensor(out_shape, device=idx.device)
    taps = kernel_offsets(geometry.kernel_size).to(idx.device) * dilation  # [K, 3]

    # Candidate outputs of every (input, tap) pair: o = (i + p - k d) / s when that divides evenly.
    numerator = idx[:, None, 1:] + padding - taps  # [N, K, 3]
    valid = (numerator >= 0).all(dim=-1)
    numerator = torch.clamp(numerator, min=0)
    quotient = numerator // stride
    valid = valid & (numerator == quotient * stride).all(dim=-1) & (quotient < out_upper).all(dim=-1)
    out_depth, out_height, out_width = out_shape
    key = ((idx[:, None, 0] * out_depth + quotient[..., 0]) * out_height + quotient[..., 1]) * out_width \
        + quotient[..., 2]
    num_cells = batch_size * out_depth * out_height * out_width
    valid = valid.long()
    key = (key * valid + num_cells * (1 - valid)).reshape(-1)  # invalid pairs land in one spare cell
    occupied = torch.zeros(num_cells + 1, dtype=torch.uint8, device=idx.device)
    occupied = occupied.index_put((key,), torch.ones_like(key, dtype=torch.uint8))
    out_keys = torch.nonzero(occupied[:num_cells]).squeeze(1)
    out_indices = _decompose(out_keys, batch_size, out_shape)

    out = out_indices.long()
    table = build_site_table(indices, spatial_shape, batch_size)
    neighbors = lookup_sites(table, out[:, None, 0], out[:, None, 1:] * stride - padding + taps)
    return IndexMap(out_indices, out_shape, neighbors, indices, list(spatial_shape), geometry, subm=False)


def inverse_index_map(forward: IndexMap) -> IndexMap:
    """The map of ``SparseInverseConv3d``: the transpose of a regular convolution's map.

    Its outputs are the forward convolution's input sites; output ``i`` reads forward output ``o`` through tap
    ``k`` exactly when the forward map had ``i`` feed ``o`` through ``k``. For a fixed tap that relation is
    one-to-one, so the transpose is a scatter without collisions.
    """
    if forward.subm:
        raise ValueError("an inverse convolution needs the map of a regular (non-submanifold) convolution")
    neighbors = forward.neighbors
    num_out, volume = neighbors.shape
    num_in = forward.in_indices.shape[0]
    tap = torch.arange(volume, device=neighbors.device)
    slot = (neighbors * volume + tap).reshape(-1)  # missing inputs (row N) land in a spare last row
    source = torch.arange(num_out, device=neighbors.device)[:, None].expand(num_out, volume).reshape(-1)
    transposed = torch.zeros((num_in + 1) * volume, dtype=torch.long, device=neighbors.device) + num_out
    transposed = transposed.index_put((slot,), source)
    inverse = transposed.view(num_in + 1, volume)[:num_in]
    return IndexMap(forward.in_indices, list(forward.in_spatial_shape), inverse, forward.out_indices,
                    list(forward.out_spatial_shape), forward.geometry, subm=False)
