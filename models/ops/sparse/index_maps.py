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
  columns in a ``uint8`` grid over the output's (padded) B x H x W cells, then the z of each such column, read
  from the bit masks of z occupancy of the input columns under it. They come out unique and sorted by
  (b, y, x, z), and the two stages are already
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

from ..lookup import NONZERO_BLOCK, arange32, lookup, scatter, sparse_nonzero

__all__ = [
    "ConvGeometry",
    "IndexMap",
    "SiteTable",
    "build_site_table",
    "site_table",
    "gather_neighbors",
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
        column_of_cell (Tensor[B * Hp * Wp], int32 or int16): column id (1..C) of each cell of the padded
            bird's-eye grid, stored as ``id - id_shift``; id 0, an empty column, for unoccupied and margin cells
            (so the table starts as one value, one memset). Ids need not be compact: an input level's table
            names a column by one of its sites (C = N), an output level's by rank. Read it with
            :meth:`stored_columns`.
        row_of_column_z (Tensor[(C + 1) * Dp], int32): row of site (column, padded z); ``N`` where none.
        low, high (tuple): margins below and above each axis (z, y, x); padded (tuple): padded grid ``(Dp, Hp, Wp)``.
        id_shift (int): 0 for an int32 table; 32768 for an int16 one, which holds ids 0..65535 (see
            :func:`build_site_table`).
        column_axes (tuple | None): ``(b, y, x)`` of column ids 1..C, three ``[C]`` int32 tensors in unpadded
            coordinates, where the table's builder had them (an output level's): a strided conv leaving the level
            then selects its output columns from these C columns instead of all sites (2.2-2.4 sites per column
            at KITTI's second and third levels).
    """

    column_of_cell: torch.Tensor
    row_of_column_z: torch.Tensor
    low: Triple
    padded: Triple
    batch_size: int
    high: Triple = (0, 0, 0)
    column_axes: tuple | None = None
    id_shift: int = 0

    def stored_columns(self, cells: torch.Tensor) -> torch.Tensor:
        """``column_of_cell[cells]`` as int32: the column ids minus :attr:`id_shift`, which callers add to a
        constant of their own arithmetic rather than in a pass of its own."""
        return _stored_columns(self.column_of_cell, cells)

    def covers(self, low: Triple, high: Triple) -> bool:
        return all(a >= b for a, b in zip(self.low + self.high, low + high))


_INT16_IDS = 1 << 16  # column ids an int16 table holds, stored shifted by half of that


def _stored_columns(column_of_cell: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    stored = lookup(column_of_cell, cells)
    return stored if stored.dtype == torch.int32 else stored.int()


def build_site_table(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                     low: Triple = (0, 0, 0), high: Triple = (0, 0, 0), max_sites: int | None = None) -> SiteTable:
    """The lookup table of the sites ``indices [N, 4]`` (int32, unique) in a ``(D, H, W)`` grid, padded by
    ``low`` / ``high`` cells per axis (z, y, x).

    A column is named by one of its sites (the last one, by a scatter-max of ``row + 1``) rather than by its rank
    among the occupied columns: no NonZero over the bird's-eye grid (2.3M cells at KITTI's full resolution) and
    no second scatter, for a row table of ``(N + 1) * Dp`` entries instead of ``(C + 1) * Dp``.

    ``max_sites``: a bound on ``N`` the caller guarantees (the voxelizer's cap). Below 65,536 the column table
    is int16, ids stored as ``id - 32768``: at KITTI's full resolution that halves the 9 MB that are filled and
    copied (in onnxruntime, ScatterElements 1.5 -> 0.8 ms on KITTI 000008)."""
    padded = tuple(n + lo + hi for n, lo, hi in zip(spatial_shape, low, high))
    depth, height, width = padded
    idx = indices.int()
    device = idx.device
    num_sites = idx.shape[0]
    cell = (idx[:, 0] * height + idx[:, 2] + low[1]) * width + idx[:, 3] + low[2]
    num_cells = batch_size * height * width
    ids = arange32(1, num_sites, device)
    if max_sites is not None and max_sites < _INT16_IDS:
        shift = _INT16_IDS // 2
        empty = torch.full((num_cells,), -shift, dtype=torch.int16, device=device)
        column_of_cell = scatter(empty, cell, (ids - shift).to(torch.int16), reduce="amax")
    else:
        shift = 0
        column_of_cell = scatter(torch.zeros(num_cells, dtype=torch.int32, device=device), cell, ids, reduce="amax")
    slot = _stored_columns(column_of_cell, cell) * depth + idx[:, 1] + (low[0] + shift * depth)
    row_of_column_z = torch.full(((num_sites + 1) * depth,), num_sites, dtype=torch.int32, device=device)
    row_of_column_z = scatter(row_of_column_z, slot, arange32(0, num_sites, device))
    return SiteTable(column_of_cell, row_of_column_z, tuple(low), padded, batch_size, tuple(high), id_shift=shift)


def site_table(tables: list[SiteTable] | None, indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
               low: Triple, high: Triple, max_sites: int | None = None) -> SiteTable:
    """A table of ``indices`` with at least the margins ``low`` / ``high``: one from ``tables`` (the tables
    already built for these sites, shared by every convolution of a level) or a new one, added to it. A new
    table gets the larger of the two margins on both sides, so the level's other convolutions (a submanifold
    conv and the strided conv that leaves the level) can use it too; wider margins change no row. ``max_sites``:
    see :func:`build_site_table`."""
    if tables is None:
        return build_site_table(indices, spatial_shape, batch_size, low, high, max_sites)
    for table in tables:
        if table.covers(low, high):
            return table
    margin = tuple(max(a, b, c) for a, b, c in zip(low, high, (1, 1, 1)))
    table = build_site_table(indices, spatial_shape, batch_size, margin, margin, max_sites)
    tables.append(table)
    return table


def gather_neighbors(table: SiteTable, sites: torch.Tensor | tuple, base_shift: Triple, taps: tuple,
                     columns: torch.Tensor | None = None) -> torch.Tensor:
    """Rows ``[M, K]`` (int32) of the sites at ``(z, y, x) + base_shift + (tz, ty, tx)`` for every tap
    combination (z-outer, x-inner); ``N`` where absent. The table's margins must cover every offset.

    ``sites``: ``[M, 4]`` (batch, z, y, x), or those four ``[M]`` columns apart (an output level has them before
    they are stacked: multiplying the stacked ``[M, 4]`` by the stride broadcasts over an axis of 4, which
    onnxruntime runs several times slower than four ``[M]`` products).

    Separable: the column lookup depends on (ty, tx) only and is one gather of ``base cell + constant``; the z
    offset is added to the column's row slot last. The column lookup is tap-major (``[ky * kx, M]``: onnxruntime
    broadcasts over a long inner axis about 10x faster than over a short one) and transposed; the row lookup is
    site-major, its z taps concatenated from scalar adds. Transposing the ``[K, M]`` rows instead, as before,
    moved 3x more and read the row table in ``K`` sweeps over all sites rather than ``K`` nearby slots per site:
    in a graph of the paper preset's maps alone, 58.8 ms on the full sweep 000005 against 52.4.

    ``columns``: the sites' ``[ky * kx, M]`` column lookup (:meth:`SiteTable.stored_columns`), where the caller has
    it already (a strided conv's output sites, from their output columns'); ``y`` and ``x`` are not read then."""
    if isinstance(sites, torch.Tensor):
        sites = sites.int()
        sites = (sites[:, 0], sites[:, 1], sites[:, 2], sites[:, 3])
    b, z, y, x = sites
    depth, height, width = table.padded
    if columns is None:
        ty, tx = (torch.tensor(t, dtype=torch.int32, device=b.device) for t in taps[1:])
        y0 = y + (base_shift[1] + table.low[1])
        x0 = x + (base_shift[2] + table.low[2])
        cell0 = (b * height + y0) * width + x0  # [M]
        yx_offsets = (ty[:, None] * width + tx[None, :]).reshape(-1)  # [ky * kx]
        columns = table.stored_columns(yx_offsets[:, None] + cell0[None, :])  # [ky * kx, M]
    z0 = z + (base_shift[0] + table.low[0] + table.id_shift * depth)
    base = (columns * depth + z0[None, :]).t()  # [M, ky * kx]
    slots = torch.cat([base + t if t else base for t in taps[0]], dim=1) if len(taps[0]) > 1 else base  # [M, K]
    return lookup(table.row_of_column_z, slots)


def _taps(geometry: ConvGeometry) -> tuple:
    return tuple(tuple(k * d for k in range(size)) for size, d in zip(geometry.kernel_size, geometry.dilation))


def submanifold_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                          geometry: ConvGeometry, tables: list[SiteTable] | None = None,
                          max_sites: int | None = None) -> IndexMap:
    """Submanifold map: outputs are the input sites; tap ``k`` reads the site at ``(k - ks // 2) * dilation``.
    ``tables``: the sites' tables, shared with the level's other convolutions; ``max_sites``: a guaranteed bound
    on the number of sites (:func:`build_site_table`)."""
    if any(k % 2 == 0 for k in geometry.kernel_size):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {geometry.kernel_size}")
    reach = tuple((k // 2) * d for k, d in zip(geometry.kernel_size, geometry.dilation))
    table = site_table(tables, indices, spatial_shape, batch_size, reach, reach, max_sites)
    neighbors = gather_neighbors(table, indices, tuple(-r for r in reach), _taps(geometry))
    return IndexMap(indices, list(spatial_shape), neighbors, indices, list(spatial_shape), geometry, subm=True)


# A column's z occupancy is a row of int32 bit masks, 31 z slots to a word (the sign bit left clear, so that every
# bit window is a non-negative int32 constant): KITTI's first level (43 padded cells) takes two words, the later
# ones (23, 13 and 7) one. Not int64 words: OpenVINO's CPU plugin runs int64 arithmetic in 32 bits.
_MASK_BITS = 31


def _output_columns(qy, qx, vy, vx, batch: torch.Tensor, batch_size: int,
                    out_shape: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stage 1 of the output sites: the occupied bird's-eye columns of the output, padded by one cell.

    From per-axis candidates ``[c, N]`` (int32) of the input's sites or columns (``batch [N]`` their batch
    indices), returns the flat padded cells of the
    occupied columns (int32, sorted by b, y, x) and the output's column table (``column_of_cell``: id 1..C by
    rank). Every candidate, valid or not, lies inside the padded grid (see :func:`_axis_candidates`), so the grid
    is marked by a scatter-max of the validity itself: an invalid candidate writes 0 and cannot erase a valid
    one. (Redirecting invalid ones to a spare cell took a Where per stage, 0.4-1.8 ms each in onnxruntime on
    KITTI's full sweeps, and a slice to drop that cell.)"""
    _, height, width = (n + 2 for n in out_shape)
    num_cells = batch_size * height * width
    cell = (batch[None, None, :] * height + qy[:, None, :] + 1) * width + qx[None, :, :] + 1  # [cy, cx, N]
    valid_yx = vy[:, None, :] & vx[None, :, :]
    grid_len = -(-num_cells // NONZERO_BLOCK) * NONZERO_BLOCK  # whole blocks for sparse_nonzero
    occupied = scatter(torch.zeros(grid_len, dtype=torch.uint8, device=batch.device), cell,
                       valid_yx.to(torch.uint8), reduce="amax")
    columns = sparse_nonzero(occupied)
    column_of_cell = scatter(torch.zeros(num_cells, dtype=torch.int32, device=batch.device), columns,
                             arange32(1, columns.shape[0], batch.device))  # 0: the empty column
    return columns, column_of_cell


def _column_z_masks(table: SiteTable, indices: torch.Tensor, words: int) -> torch.Tensor:
    """Per column id of ``table``, the padded z slots of its sites as bits of ``words`` int32 words
    (``[(C + 1) * words]``, a column's words together; slot ``j`` is bit ``j % _MASK_BITS`` of word
    ``j // _MASK_BITS``).

    Sites are unique, so each (column, z) bit is added once and the scatter-add is a bitwise or."""
    depth, height, width = table.padded
    b, z, y, x = indices[:, 0], indices[:, 1], indices[:, 2], indices[:, 3]
    column = table.stored_columns((b * height + y + table.low[1]) * width + x + table.low[2])
    slot = z + table.low[0]
    device = indices.device
    bits = lookup(torch.tensor([1 << (j % _MASK_BITS) for j in range(depth)], dtype=torch.int32, device=device), slot)
    if words > 1:  # the word of each slot, with the shift of int16 ids folded in
        word_of_slot = [j // _MASK_BITS + table.id_shift * words for j in range(depth)]
        column = column * words + lookup(torch.tensor(word_of_slot, dtype=torch.int32, device=device), slot)
    elif table.id_shift:
        column = column + table.id_shift
    masks = torch.zeros(table.row_of_column_z.shape[0] // depth * words, dtype=torch.int32, device=device)
    return scatter(masks, column, bits, reduce="sum")


def _slots_from_column_masks(table: SiteTable, indices: torch.Tensor, column_axes: tuple, geometry: ConvGeometry,
                             out_depth: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stage 2 of the output sites by the input columns' z masks: which z of each output column has an input in
    its window. Returns the flat positions ``column_rank * out_depth + z`` (int32, ascending) of the output sites,
    and the input columns under each output column (``[ky * kx, C_out]``, :meth:`SiteTable.stored_columns`).

    Per output column, the masks of the input columns under its (ky, kx) taps are or-ed; output z reads the
    bits ``z * s - p + kz * d``, one and with a constant window per output z and word. That is ``ky * kx``
    lookups per output column and word, and one write per input site, where marking every
    (column, z) candidate of every input site in a grid was 8 writes per site for a 3x3x3 stride-2 kernel
    (ScatterElements runs them on one thread: 4.7 ms for the 603k candidates of KITTI's second level on a full
    sweep, 2.6 ms for the 303k of its first)."""
    b, y, x = column_axes
    depth, height, width = table.padded
    _, sy, sx = geometry.stride
    pz, py, px = geometry.padding
    tz, ty, tx = _taps(geometry)
    words = -(-depth // _MASK_BITS)
    device = b.device
    masks = _column_z_masks(table, indices, words)
    cell0 = (b * height + y * sy + (table.low[1] - py)) * width + x * sx + (table.low[2] - px)  # [C_out]
    yx_offsets = torch.tensor([dy * width + dx for dy in ty for dx in tx], dtype=torch.int32, device=device)
    under_columns = table.stored_columns(yx_offsets[:, None] + cell0[None, :])  # [ky * kx, C_out]
    column = under_columns
    if words > 1:
        word = arange32(table.id_shift * words, words, device)  # the shift of int16 ids folded in
        column = (column * words)[:, None, :] + word[None, :, None]  # [ky * kx, words, C_out]
    elif table.id_shift:
        column = column + table.id_shift
    under = lookup(masks, column)
    mask = under[0]
    for k in range(1, under.shape[0]):
        mask = mask | under[k]  # [C_out] or [words, C_out]
    # Output z reads the slots z * s - p + low + t (t the z taps): a window of bits per output z, in one word or
    # straddling several, and-ed with the or-ed masks word by word. No shifts: OpenVINO's CPU plugin divides int32
    # in float32, which rounds masks above 2**24 (the first level's words use 31 bits), and the and is needed anyway.
    first = [z * geometry.stride[0] - pz + table.low[0] for z in range(out_depth)]
    hit = None
    for w in range(words):
        window = [sum(1 << ((j + t) % _MASK_BITS) for t in tz if (j + t) // _MASK_BITS == w) for j in first]
        if any(window):
            word = mask[w] if words > 1 else mask
            part = word[:, None] & torch.tensor(window, dtype=torch.int32, device=device)[None, :]  # [C_out, D_out]
            hit = part if hit is None else hit | part
    return torch.nonzero(hit.reshape(-1)).squeeze(1).int(), under_columns


def _output_sites(idx: torch.Tensor, batch_size: int, out_shape: list[int], table: SiteTable,
                  geometry: ConvGeometry) -> tuple[torch.Tensor, tuple, SiteTable, torch.Tensor]:
    """Output sites ``[M, 4]`` (sorted by b, y, x, z) of a regular convolution of the input sites ``idx [N, 4]``
    (int32) with site table ``table``, the same four columns ``[M]`` apart, their site table with a margin
    of one cell on every side (what a following 3x3x3 convolution needs), and the input columns under each
    output site (``[ky * kx, M]``, for :func:`gather_neighbors`).

    Stage 1 selects the output's bird's-eye columns from the per-axis candidates (:func:`_axis_candidates`) of
    the input's columns (or of its sites, where the table does not list its columns); stage 2 the z of each
    output column, from the input columns' z masks."""
    out_depth = out_shape[0]
    depth, height, width = (n + 2 for n in out_shape)  # padded by one cell on both sides
    device = idx.device
    taps = _taps(geometry)

    def candidates(coord, axis):
        return _axis_candidates(coord, geometry.stride[axis], geometry.padding[axis], taps[axis], out_shape[axis])

    if table.column_axes is not None:
        in_b, in_y, in_x = table.column_axes
    else:
        in_b, in_y, in_x = idx[:, 0], idx[:, 2], idx[:, 3]
    (qy, vy), (qx, vx) = candidates(in_y, 1), candidates(in_x, 2)
    columns, column_of_cell = _output_columns(qy, qx, vy, vx, in_b, batch_size, out_shape)
    num_columns = columns.shape[0]
    rest = columns // width
    column_x = columns - rest * width - 1
    column_b = rest // height
    column_y = rest - column_b * height - 1
    flat, under_columns = _slots_from_column_masks(table, idx, (column_b, column_y, column_x), geometry, out_depth)
    num_out = flat.shape[0]
    rank = flat // out_depth
    z = flat - rank * out_depth
    # An output site's input columns are its output column's: read them in ascending rank, not again from the
    # bird's-eye table at random (9 lookups per site of a 4.5 MB table on KITTI's first level).
    taps_yx = under_columns.shape[0]
    column_slot = (arange32(0, taps_yx, device) * num_columns)[:, None] + rank[None, :]  # [ky * kx, M]
    site_columns = lookup(under_columns.reshape(-1), column_slot)
    b, y, x = (lookup(axis, rank) for axis in (column_b, column_y, column_x))
    out_indices = torch.stack([b, z, y, x], dim=1)
    out_slots = (rank + 1) * depth + z + 1  # column ids start at 1; z padded by one
    row_of_column_z = torch.full(((num_columns + 1) * depth,), num_out, dtype=torch.int32, device=device)
    row_of_column_z = scatter(row_of_column_z, out_slots, arange32(0, num_out, device))
    out_table = SiteTable(column_of_cell, row_of_column_z, (1, 1, 1), (depth, height, width), batch_size, (1, 1, 1),
                          (column_b, column_y, column_x))
    return out_indices, (b, z, y, x), out_table, site_columns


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
    # Clamped into [0, out_size], so that invalid candidates too stay inside the grid padded by one cell.
    return quotient.clamp(0, out_size), valid


def conv_index_map(indices: torch.Tensor, spatial_shape: list[int], batch_size: int,
                   geometry: ConvGeometry, tables: list[SiteTable] | None = None,
                   max_sites: int | None = None) -> IndexMap:
    """Map of a regular (strided, padded) sparse convolution.

    Output ``o`` reads input ``i = o * stride - padding + k * dilation`` through tap ``k``, so the output sites
    are every ``o`` with at least one active input in its window, exactly spconv's set, found in the two
    selection stages of :func:`_output_sites`. ``tables`` and ``max_sites`` as for :func:`submanifold_index_map`.
    """
    idx = indices.int()
    out_shape = geometry.output_shape(spatial_shape)
    taps = _taps(geometry)
    # Input positions o * s - p + k d range over [-p, (out - 1) s - p + (k - 1) d]: pad the table to cover them.
    low = tuple(geometry.padding)
    high = tuple(max(0, (o - 1) * st - p + t[-1] - (n - 1)) for o, st, p, t, n in
                 zip(out_shape, geometry.stride, geometry.padding, taps, spatial_shape))
    table = site_table(tables, indices, spatial_shape, batch_size, low, high, max_sites)
    out_indices, out_axes, out_table, site_columns = _output_sites(idx, batch_size, out_shape, table, geometry)
    b, z, y, x = out_axes  # y and x are not read: the sites' input columns come with them
    z_in = z if geometry.stride[0] == 1 else z * geometry.stride[0]
    neighbors = gather_neighbors(table, (b, z_in, y, x), tuple(-p for p in geometry.padding), taps, site_columns)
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
