"""Index maps ("rulebooks") of sparse convolutions, built from integer coordinates alone.

A map says, for every output site and kernel tap, which input row feeds it. It is computed apart from the
convolution's arithmetic (``gather_gemm``) so that an exporter can place the map construction where it is
cheapest, and it uses only operations that ``torch.onnx.export`` (dynamo, opset 18) turns into standard ONNX:
no sort, no Unique, no searchsorted, no data-dependent Python control flow.

Two constructions carry everything:

* a **site table** answers "which row holds site (b, z, y, x)?" with two gathers: a dense per-column table over
  the bird's-eye grid (B x H x W cells, a few MB even at 1600 x 1408) gives a compact column id, and a
  ``[columns + 1, D]`` table gives the row. A full-resolution dense table (B x D x H x W, 92M cells for KITTI)
  would cost ~100 ms of memset alone; the column tables cost a few. Both are padded by the convolution's reach,
  so a neighbour lookup is ``base + constant offset`` with no bounds checks, and the column gather is done once
  per (dy, dx), not per tap.
* **output sites** of a strided or padded convolution are found in two NonZero stages: candidate bird's-eye
  columns in a ``uint8`` grid over the output's (padded) B x H x W cells, then candidate (column, z) slots in a
  ``[columns + 1, D]`` grid. They come out unique and sorted by (b, y, x, z), and the two stages are already
  the output level's site table, so the next level's convolutions build none. (A single occupancy grid over
  B x D x H x W would be 12M cells at KITTI's second level.)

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
    "site_table",
    "gather_neighbors",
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
        out_table (SiteTable | None): the output sites' lookup table, when building the map produced it.
    """

    out_indices: torch.Tensor
    out_spatial_shape: list[int]
    neighbors: torch.Tensor
    in_indices: torch.Tensor
    in_spatial_shape: list[int]
    geometry: ConvGeometry
    subm: bool
    out_table: "SiteTable | None" = None


@dataclass
class SiteTable:
    """Row lookup for a set of unique sites, padded by a margin so that offset lookups need no bounds checks.

    Attributes:
        column_of_cell (Tensor[B * Hp * Wp], int64): compact column id (1..C) of each cell of the padded
            bird's-eye grid; 0, an empty column, for unoccupied and margin cells (so the table starts as zeros,
            one memset, rather than zeros plus a fill value, a second pass over the grid).
        row_of_column_z (Tensor[(C + 1) * Dp], int64): row of site (column, padded z); ``N`` where none.
        low, high (tuple): margins below and above each axis (z, y, x); padded (tuple): padded grid ``(Dp, Hp, Wp)``.
    """

    column_of_cell: torch.Tensor
    row_of_column_z: torch.Tensor
    low: Triple
    padded: Triple
    batch_size: int
    high: Triple = (0, 0, 0)

    def covers(self, low: Triple, high: Triple) -> bool:
        return all(a >= b for a, b in zip(self.low + self.high, low + high))


def kernel_offsets(kernel_size: Triple) -> torch.Tensor:
    """Tap positions ``[K, 3]`` (kz, ky, kx), z-outer and x-inner as in spconv's weight layout."""
    kz, ky, kx = kernel_size
    grid = torch.meshgrid(torch.arange(kz), torch.arange(ky), torch.arange(kx), indexing="ij")
    return torch.stack(grid, dim=-1).reshape(-1, 3)


def build_site_table(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                     low: Triple = (0, 0, 0), high: Triple = (0, 0, 0)) -> SiteTable:
    """The lookup table of the sites ``indices [N, 4]`` (int32, unique) in a ``(D, H, W)`` grid, padded by
    ``low`` / ``high`` cells per axis (z, y, x)."""
    padded = tuple(n + lo + hi for n, lo, hi in zip(spatial_shape, low, high))
    depth, height, width = padded
    idx = indices.long()
    num_sites = idx.shape[0]
    cell = (idx[:, 0] * height + idx[:, 2] + low[1]) * width + idx[:, 3] + low[2]
    num_cells = batch_size * height * width
    occupied = torch.zeros(num_cells, dtype=torch.uint8, device=idx.device)
    occupied = occupied.index_put((cell,), torch.ones_like(cell, dtype=torch.uint8))
    columns = torch.nonzero(occupied).squeeze(1)  # occupied cells, sorted
    num_columns = columns.shape[0]
    column_of_cell = torch.zeros(num_cells, dtype=torch.long, device=idx.device)
    column_of_cell = column_of_cell.index_put((columns,), torch.arange(1, num_columns + 1, device=idx.device))
    slot = column_of_cell.index_select(0, cell) * depth + idx[:, 1] + low[0]
    row_of_column_z = torch.full(((num_columns + 1) * depth,), num_sites, dtype=torch.long, device=idx.device)
    row_of_column_z = row_of_column_z.index_put((slot,), torch.arange(num_sites, device=idx.device))
    return SiteTable(column_of_cell, row_of_column_z, tuple(low), padded, batch_size, tuple(high))


def site_table(tables: list[SiteTable] | None, indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
               low: Triple, high: Triple) -> SiteTable:
    """A table of ``indices`` with at least the margins ``low`` / ``high``: one from ``tables`` (the tables
    already built for these sites, shared by every convolution of a level) or a new one, added to it. A new
    table gets the larger of the two margins on both sides, so the level's other convolutions (a submanifold
    conv and the strided conv that leaves the level) can use it too; wider margins change no row."""
    if tables is None:
        return build_site_table(indices, spatial_shape, batch_size, low, high)
    for table in tables:
        if table.covers(low, high):
            return table
    margin = tuple(max(a, b, c) for a, b, c in zip(low, high, (1, 1, 1)))
    table = build_site_table(indices, spatial_shape, batch_size, margin, margin)
    tables.append(table)
    return table


def gather_neighbors(table: SiteTable, sites: torch.Tensor, base_shift: Triple, taps: tuple) -> torch.Tensor:
    """Rows ``[M, K]`` of the sites at ``sites[:, 1:] + base_shift + (tz, ty, tx)`` for every tap combination
    (z-outer, x-inner); ``N`` where absent. The table's margins must cover every offset.

    Separable: the column lookup depends on (ty, tx) only and is one gather of ``base cell + constant``; the z
    offset is added to the column's row slot last."""
    tz, ty, tx = (torch.tensor(t, dtype=torch.long, device=sites.device) for t in taps)
    depth, height, width = table.padded
    s = sites.long()
    y0 = s[:, 2] + (base_shift[1] + table.low[1])
    x0 = s[:, 3] + (base_shift[2] + table.low[2])
    cell0 = (s[:, 0] * height + y0) * width + x0  # [M]
    yx_offsets = (ty[:, None] * width + tx[None, :]).reshape(-1)  # [ky * kx]
    num = s.shape[0]
    columns = table.column_of_cell.index_select(0, (cell0[:, None] + yx_offsets).reshape(-1))
    z0 = s[:, 1] + (base_shift[0] + table.low[0])
    plane = len(taps[1]) * len(taps[2])
    slots = (columns.reshape(num, 1, plane) * depth + z0[:, None, None]) + tz[None, :, None]  # [M, kz, ky * kx]
    return table.row_of_column_z.index_select(0, slots.reshape(-1)).reshape(num, len(taps[0]) * plane)


def _taps(geometry: ConvGeometry) -> tuple:
    return tuple(tuple(k * d for k in range(size)) for size, d in zip(geometry.kernel_size, geometry.dilation))


def submanifold_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                          geometry: ConvGeometry, tables: list[SiteTable] | None = None) -> IndexMap:
    """Submanifold map: outputs are the input sites; tap ``k`` reads the site at ``(k - ks // 2) * dilation``."""
    if any(k % 2 == 0 for k in geometry.kernel_size):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {geometry.kernel_size}")
    reach = tuple((k // 2) * d for k, d in zip(geometry.kernel_size, geometry.dilation))
    table = site_table(tables, indices, spatial_shape, batch_size, reach, reach)
    neighbors = gather_neighbors(table, indices, tuple(-r for r in reach), _taps(geometry))
    return IndexMap(indices, list(spatial_shape), neighbors, indices, list(spatial_shape), geometry, subm=True)


def _output_sites(per_axis_key, per_axis_valid, batch: torch.Tensor, batch_size: int,
                  out_shape: list[int]) -> tuple[torch.Tensor, SiteTable]:
    """Output sites ``[M, 4]`` (sorted by b, y, x, z) from per-axis candidates ``[N, k]``, and their site
    table with a margin of one cell on every side (what a following 3x3x3 convolution needs)."""
    (qz, qy, qx), (vz, vy, vx) = per_axis_key, per_axis_valid
    depth, height, width = (n + 2 for n in out_shape)  # padded by one cell on both sides
    device = qz.device
    # Stage 1: candidate columns (b, y, x), in padded coordinates; invalid pairs land in one spare cell.
    num_cells = batch_size * height * width
    cell = (batch[:, None, None] * height + qy[:, :, None] + 1) * width + qx[:, None, :] + 1  # [N, ky, kx]
    valid_yx = (vy[:, :, None] & vx[:, None, :]).long()
    cell = cell * valid_yx + num_cells * (1 - valid_yx)
    occupied = torch.zeros(num_cells + 1, dtype=torch.uint8, device=device)
    occupied = occupied.index_put((cell.reshape(-1),), torch.ones_like(cell.reshape(-1), dtype=torch.uint8))
    columns = torch.nonzero(occupied[:num_cells]).squeeze(1)  # sorted by (b, y, x)
    num_columns = columns.shape[0]
    column_of_cell = torch.zeros(num_cells + 1, dtype=torch.long, device=device)  # 0: the empty column
    column_of_cell = column_of_cell.index_put((columns,), torch.arange(1, num_columns + 1, device=device))
    # Stage 2: candidate (column, z) slots of the valid triples; invalid ones in one spare slot.
    column = column_of_cell.index_select(0, cell.reshape(-1)).reshape(cell.shape)  # [N, ky, kx]
    num_slots = (num_columns + 1) * depth
    slot = (column * depth)[:, None] + (qz + 1)[:, :, None, None]  # [N, kz, ky, kx]
    valid = (vz[:, :, None, None] & (valid_yx > 0)[:, None]).long()
    slot = (slot * valid + num_slots * (1 - valid)).reshape(-1)
    taken = torch.zeros(num_slots + 1, dtype=torch.uint8, device=device)
    taken = taken.index_put((slot,), torch.ones_like(slot, dtype=torch.uint8))
    out_slots = torch.nonzero(taken[:num_slots]).squeeze(1)  # sorted by (column, z)
    num_out = out_slots.shape[0]
    out_column = out_slots // depth
    z = out_slots - out_column * depth - 1
    flat = columns.index_select(0, out_column - 1)  # columns are >= 1 here
    x = flat - (flat // width) * width - 1
    rest = flat // width
    y = rest - (rest // height) * height - 1
    b = rest // height
    out_indices = torch.stack([b, z, y, x], dim=1).int()
    row_of_column_z = torch.full((num_slots,), num_out, dtype=torch.long, device=device)
    row_of_column_z = row_of_column_z.index_put((out_slots,), torch.arange(num_out, device=device))
    table = SiteTable(column_of_cell[:num_cells], row_of_column_z, (1, 1, 1), (depth, height, width), batch_size,
                      (1, 1, 1))
    return out_indices, table


def conv_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                   geometry: ConvGeometry, tables: list[SiteTable] | None = None) -> IndexMap:
    """Map of a regular (strided, padded) sparse convolution.

    Output ``o`` reads input ``i = o * stride - padding + k * dilation`` through tap ``k``, so the output sites
    are every ``o`` with at least one active input in its window, exactly spconv's set. Candidates are
    computed per axis (``[N, k]`` each) and combined only in the two selection stages of :func:`_output_sites`.
    """
    idx = indices.long()
    out_shape = geometry.output_shape(spatial_shape)
    taps = _taps(geometry)
    per_axis_key, per_axis_valid = [], []
    for axis in range(3):
        t = torch.tensor(taps[axis], dtype=torch.long, device=idx.device)
        numerator = idx[:, axis + 1, None] + geometry.padding[axis] - t[None, :]  # [N, k]
        clamped = torch.clamp(numerator, min=0)
        quotient = clamped // geometry.stride[axis]
        valid = (numerator >= 0) & (quotient * geometry.stride[axis] == clamped) & (quotient < out_shape[axis])
        per_axis_key.append(quotient)
        per_axis_valid.append(valid)
    out_indices, out_table = _output_sites(per_axis_key, per_axis_valid, idx[:, 0], batch_size, out_shape)

    # Input positions o * s - p + k d range over [-p, (out - 1) s - p + (k - 1) d]: pad the table to cover them.
    low = tuple(geometry.padding)
    high = tuple(max(0, (o - 1) * st - p + t[-1] - (n - 1)) for o, st, p, t, n in
                 zip(out_shape, geometry.stride, geometry.padding, taps, spatial_shape))
    table = site_table(tables, indices, spatial_shape, batch_size, low, high)
    base = out_indices.long() * torch.tensor([1, *geometry.stride], device=idx.device)
    neighbors = gather_neighbors(table, base, tuple(-p for p in geometry.padding), taps)
    return IndexMap(out_indices, out_shape, neighbors, indices, list(spatial_shape), geometry, subm=False,
                    out_table=out_table)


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
