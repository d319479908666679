"""Index maps ("rulebooks") of sparse convolutions, built from integer coordinates alone.

A map says, for every output site and kernel tap, which input row feeds it. It is computed apart from the
convolution's arithmetic (``gather_gemm``) so that an exporter can place the map construction where it is
cheapest, and it uses only operations that ``torch.onnx.export`` (dynamo, opset 18) turns into standard ONNX:
no sort, no Unique, no searchsorted, no data-dependent Python control flow.

Two constructions carry everything:

* a **site table** answers "which row holds site (b, z, y, x)?" with two gathers: a dense per-column table over
  the bird's-eye grid (B x H x W cells, a few MB even at 1600 x 1408) gives a column id, and a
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

Every table, key and map is int32 (grids and site counts stay far below 2**31), read and written through
``ops.lookup``: onnxruntime's int32 arithmetic and GatherElements run several times faster than their int64 and
Gather forms.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..lookup import NONZERO_BLOCK, arange32, lookup, ones_uint8, scatter, sparse_nonzero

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
        neighbors (Tensor[M, K], int32): input row feeding output ``m`` through tap ``k``; ``N`` (the number of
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
        column_of_cell (Tensor[B * Hp * Wp (+ 1)], int32): column id (1..C) of each cell of the padded bird's-eye
            grid (an output level's table has one spare cell more, always 0); 0, an empty column, for unoccupied
            and margin cells (so the table starts as zeros, one memset, rather than zeros plus a fill value, a
            second pass over the grid). Ids need not be compact: an input
            level's table names a column by one of its sites (C = N), an output level's by rank.
        row_of_column_z (Tensor[(C + 1) * Dp], int32): row of site (column, padded z); ``N`` where none.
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
    ``low`` / ``high`` cells per axis (z, y, x).

    A column is named by one of its sites (the last one, by a scatter-max of ``row + 1``) rather than by its rank
    among the occupied columns: no NonZero over the bird's-eye grid (2.3M cells at KITTI's full resolution) and
    no second scatter, for a row table of ``(N + 1) * Dp`` entries instead of ``(C + 1) * Dp``."""
    padded = tuple(n + lo + hi for n, lo, hi in zip(spatial_shape, low, high))
    depth, height, width = padded
    idx = indices.int()
    device = idx.device
    num_sites = idx.shape[0]
    cell = (idx[:, 0] * height + idx[:, 2] + low[1]) * width + idx[:, 3] + low[2]
    num_cells = batch_size * height * width
    column_of_cell = scatter(torch.zeros(num_cells, dtype=torch.int32, device=device), cell,
                             arange32(1, num_sites, device), reduce="amax")
    slot = lookup(column_of_cell, cell) * depth + idx[:, 1] + low[0]
    row_of_column_z = torch.full(((num_sites + 1) * depth,), num_sites, dtype=torch.int32, device=device)
    row_of_column_z = scatter(row_of_column_z, slot, arange32(0, num_sites, device))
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


def gather_neighbors(table: SiteTable, sites: torch.Tensor | tuple, base_shift: Triple, taps: tuple) -> torch.Tensor:
    """Rows ``[M, K]`` (int32) of the sites at ``(z, y, x) + base_shift + (tz, ty, tx)`` for every tap
    combination (z-outer, x-inner); ``N`` where absent. The table's margins must cover every offset.

    ``sites``: ``[M, 4]`` (batch, z, y, x), or those four ``[M]`` columns apart (an output level has them before
    they are stacked: multiplying the stacked ``[M, 4]`` by the stride broadcasts over an axis of 4, which
    onnxruntime runs several times slower than four ``[M]`` products).

    Separable: the column lookup depends on (ty, tx) only and is one gather of ``base cell + constant``; the z
    offset is added to the column's row slot last. Built tap-major (``[taps, M]``) and transposed once at the
    end: onnxruntime broadcasts over a long inner axis about 10x faster than over a short one."""
    if isinstance(sites, torch.Tensor):
        sites = sites.int()
        sites = (sites[:, 0], sites[:, 1], sites[:, 2], sites[:, 3])
    b, z, y, x = sites
    tz, ty, tx = (torch.tensor(t, dtype=torch.int32, device=b.device) for t in taps)
    depth, height, width = table.padded
    y0 = y + (base_shift[1] + table.low[1])
    x0 = x + (base_shift[2] + table.low[2])
    cell0 = (b * height + y0) * width + x0  # [M]
    yx_offsets = (ty[:, None] * width + tx[None, :]).reshape(-1)  # [ky * kx]
    num = b.shape[0]
    columns = lookup(table.column_of_cell, yx_offsets[:, None] + cell0[None, :])  # [ky * kx, M]
    z0 = z + (base_shift[0] + table.low[0])
    slots = (columns * depth + z0[None, :])[None] + tz[:, None, None]  # [kz, ky * kx, M]
    return lookup(table.row_of_column_z, slots).reshape(len(taps[0]) * len(yx_offsets), num).t()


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
                  out_shape: list[int]) -> tuple[torch.Tensor, tuple, SiteTable]:
    """Output sites ``[M, 4]`` (sorted by b, y, x, z) from per-axis candidates ``[c, N]`` (int32), the same
    four columns ``[M]`` apart, and their site table with a margin of one cell on every side (what a following
    3x3x3 convolution needs). Candidates are combined with the site axis last, as in :func:`gather_neighbors`."""
    (qz, qy, qx), (vz, vy, vx) = per_axis_key, per_axis_valid
    depth, height, width = (n + 2 for n in out_shape)  # padded by one cell on both sides
    device = qz.device
    # Stage 1: candidate columns (b, y, x), in padded coordinates; invalid pairs land in one spare cell.
    num_cells = batch_size * height * width
    cell = (batch[None, None, :] * height + qy[:, None, :] + 1) * width + qx[None, :, :] + 1  # [cy, cx, N]
    valid_yx = vy[:, None, :] & vx[None, :, :]
    cell = torch.where(valid_yx, cell, num_cells)
    # The grid is rounded up to whole blocks of sparse_nonzero, and marked with the validity itself, so the
    # spare cell stays 0 (every write there is 0, every write to a real cell 1) and needs no slicing off.
    grid_len = -(-(num_cells + 1) // NONZERO_BLOCK) * NONZERO_BLOCK
    occupied = scatter(torch.zeros(grid_len, dtype=torch.uint8, device=device), cell, valid_yx.to(torch.uint8))
    columns = sparse_nonzero(occupied)  # sorted by (b, y, x)
    num_columns = columns.shape[0]
    column_of_cell = scatter(torch.zeros(num_cells + 1, dtype=torch.int32, device=device), columns,
                              arange32(1, num_columns, device))  # 0: the empty column
    # Stage 2: candidate (column, z) slots of the valid triples; invalid ones in one spare slot.
    column = lookup(column_of_cell, cell)  # [cy, cx, N]
    num_slots = (num_columns + 1) * depth
    slot = (column * depth)[None] + (qz + 1)[:, None, None, :]  # [cz, cy, cx, N]
    valid = vz[:, None, None, :] & valid_yx[None]
    slot = torch.where(valid, slot, num_slots)
    taken = scatter(torch.zeros(num_slots + 1, dtype=torch.uint8, device=device), slot, ones_uint8(slot))
    out_slots = torch.nonzero(taken[:num_slots]).squeeze(1).int()  # sorted by (column, z)
    num_out = out_slots.shape[0]
    out_column = out_slots // depth
    z = out_slots - out_column * depth - 1
    flat = lookup(columns, out_column - 1)  # columns are >= 1 here
    x = flat - (flat // width) * width - 1
    rest = flat // width
    y = rest - (rest // height) * height - 1
    b = rest // height
    out_indices = torch.stack([b, z, y, x], dim=1)
    row_of_column_z = torch.full((num_slots,), num_out, dtype=torch.int32, device=device)
    row_of_column_z = scatter(row_of_column_z, out_slots, arange32(0, num_out, device))
    # The table keeps its spare last cell (always 0, the empty column): slicing it off would copy the grid.
    table = SiteTable(column_of_cell, row_of_column_z, (1, 1, 1), (depth, height, width), batch_size, (1, 1, 1))
    return out_indices, (b, z, y, x), table


def _axis_candidates(coord: torch.Tensor, stride: int, padding: int, taps: tuple[int, ...],
                     out_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Output positions ``[c, N]`` (int32) along one axis that input ``coord [N]`` can reach, and which are real.

    Output ``o`` reads ``i`` when ``t = i + p - o * s`` is one of the taps. Those ``o`` lie in
    ``((i + p - t_max) / s, (i + p) / s]``, so ``c = t_max // s + 1`` candidates ``(i + p) // s - j`` cover them:
    2 for a stride-2 kernel of 3, where trying every tap would give 3 (and 27 instead of 8 per site over the
    three axes, which the output-site selection then has to combine)."""
    tap_set, reach = set(taps), taps[-1]
    count = reach // stride + 1
    shifted = coord + padding  # >= 0: coordinates and padding are non-negative
    top = shifted // stride
    quotient = top[None, :] - torch.arange(count, dtype=torch.int32, device=coord.device)[:, None]  # [c, N]
    tap = shifted[None, :] - quotient * stride  # in [0, reach + stride)
    if tap_set == set(range(reach + 1)):  # every offset up to the reach is a tap (no dilation)
        is_tap = tap <= reach
    else:
        is_tap = torch.zeros_like(tap, dtype=torch.bool)
        for t in taps:
            is_tap = is_tap | (tap == t)
    valid = is_tap & (quotient >= 0) & (quotient < out_size)
    return quotient.clamp(min=0), valid


def conv_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                   geometry: ConvGeometry, tables: list[SiteTable] | None = None) -> IndexMap:
    """Map of a regular (strided, padded) sparse convolution.

    Output ``o`` reads input ``i = o * stride - padding + k * dilation`` through tap ``k``, so the output sites
    are every ``o`` with at least one active input in its window, exactly spconv's set. Candidates are
    computed per axis (``[c, N]`` each) and combined only in the two selection stages of :func:`_output_sites`.
    """
    idx = indices.int()
    out_shape = geometry.output_shape(spatial_shape)
    taps = _taps(geometry)
    per_axis_key, per_axis_valid = [], []
    for axis in range(3):
        quotient, valid = _axis_candidates(idx[:, axis + 1], geometry.stride[axis], geometry.padding[axis],
                                           taps[axis], out_shape[axis])
        per_axis_key.append(quotient)
        per_axis_valid.append(valid)
    out_indices, out_axes, out_table = _output_sites(per_axis_key, per_axis_valid, idx[:, 0], batch_size, out_shape)

    # Input positions o * s - p + k d range over [-p, (out - 1) s - p + (k - 1) d]: pad the table to cover them.
    low = tuple(geometry.padding)
    high = tuple(max(0, (o - 1) * st - p + t[-1] - (n - 1)) for o, st, p, t, n in
                 zip(out_shape, geometry.stride, geometry.padding, taps, spatial_shape))
    table = site_table(tables, indices, spatial_shape, batch_size, low, high)
    base = tuple(a if st == 1 else a * st for a, st in zip(out_axes, (1, *geometry.stride)))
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
    tap = arange32(0, volume, neighbors.device)
    slot = neighbors * volume + tap  # missing inputs (row N) land in a spare last row
    source = arange32(0, num_out, neighbors.device)[:, None].expand(num_out, volume)
    transposed = torch.full(((num_in + 1) * volume,), num_out, dtype=torch.int32, device=neighbors.device)
    transposed = scatter(transposed, slot, source)
    inverse = transposed.view(num_in + 1, volume)[:num_in]
    return IndexMap(forward.in_indices, list(forward.in_spatial_shape), inverse, forward.out_indices,
                    list(forward.out_spatial_shape), forward.geometry, subm=False)
