"""Points to voxels (the mean-VFE of SECOND), in torch ops that export to standard ONNX without sorting."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .config import VoxelConfig
from .ops.lookup import arange32, lookup, scatter

__all__ = ["Voxelizer", "PillarVoxelizer", "cell_thresholds"]

MAX_POINT_FEATURES = 16


def _float32_order(values: np.ndarray) -> np.ndarray:
    """float32 -> int64 with the same order (for bisection over representable values)."""
    bits = values.astype(np.float32).view(np.int32).astype(np.int64)
    return np.where(bits < 0, -(bits & 0x7FFFFFFF), bits)


def _from_float32_order(keys: np.ndarray) -> np.ndarray:
    bits = np.where(keys < 0, (-keys) | 0x80000000, keys).astype(np.int64)
    return (bits & 0xFFFFFFFF).astype(np.uint32).view(np.float32)


def cell_thresholds(low: float, size: float, cells: int) -> np.ndarray:
    """``[cells + 1]`` float32: entry ``k`` is the smallest float32 ``p`` whose cell
    ``floor(float32(float32(p - low) / size))`` is at least ``k`` (so a point's cell is the number of entries
    ``<= p``, minus one).

    With these a cell is decided by comparisons alone, exact in any runtime: a runtime that divides by
    multiplying with the reciprocal (OpenVINO's CPU plugin does, constant divisor or not) puts some points a cell
    off, 18 voxels of 18,451 on KITTI 000002; the comparisons put them back."""
    low32, size32 = np.float32(low), np.float32(size)

    def cell(p: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return np.floor((p.astype(np.float32) - low32) / size32)

    k = np.arange(cells + 1, dtype=np.float64)
    # Bracket: the answer lies within a few cells of low + k * size; widen generously, then bisect on the order.
    lo = _float32_order(np.float32(low) + (k - 2) * np.float32(size))
    hi = _float32_order(np.float32(low) + (k + 2) * np.float32(size))
    assert np.all(cell(_from_float32_order(lo)) < k) and np.all(cell(_from_float32_order(hi)) >= k)
    while np.any(hi - lo > 1):
        mid = (lo + hi) // 2
        above = cell(_from_float32_order(mid)) >= k
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    return _from_float32_order(hi)


class Voxelizer(nn.Module):
    """Averages the points of each non-empty voxel.

    Semantics (spconv's ``PointToVoxel`` / OpenPCDet's generator): points outside ``point_range`` (lower bound
    inclusive, upper exclusive) or with a non-finite coordinate are dropped; voxels are numbered in the order in
    which their first point appears in the input; a voxel keeps its first ``max_points_per_voxel`` points in
    input order; voxels past the cap (``max_voxels_train`` in training, ``max_voxels_infer`` otherwise) are
    dropped. The result is deterministic and needs no sort: the first point of each voxel comes from a
    scatter-min, and the k-th from k rounds of it over the points not yet taken.

    Every point column is averaged (OpenPCDet's ``MeanVFE``); a point with a non-finite value in any column is
    dropped.

    Args:
        points (Tensor[N, C]): x, y, z, reflectance (C = ``num_features``: 4, or 5 with a timestamp).

    Returns:
        features (Tensor[V, C]): mean of each voxel's kept points.
        coords (Tensor[V, 3], int32): voxel cell ``(z, y, x)``.
    """

    def __init__(self, config: VoxelConfig, num_features: int = 4):
        super().__init__()
        if not 4 <= num_features <= MAX_POINT_FEATURES:
            raise ValueError(f"num_features must be 4 to {MAX_POINT_FEATURES}, got {num_features}")
        self.config = config
        self.num_features = num_features
        self.register_buffer("low", torch.tensor(config.point_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("high", torch.tensor(config.point_range[3:], dtype=torch.float32), persistent=False)
        self.register_buffer("size", torch.tensor(config.voxel_size, dtype=torch.float32), persistent=False)
        self.register_buffer("cells", torch.tensor(config.grid_size), persistent=False)
        for axis, name in enumerate("xyz"):
            table = cell_thresholds(config.point_range[axis], config.voxel_size[axis], config.grid_size[axis])
            self.register_buffer(f"thresholds_{name}", torch.from_numpy(table), persistent=False)

    @property
    def max_voxels(self) -> int:
        return self.config.max_voxels_train if self.training else self.config.max_voxels_infer

    def _cells(self, xyz: list[torch.Tensor]) -> list[torch.Tensor]:
        """In-range points' x, y, z columns ``[N]`` -> their cells ``[N]`` (int32) along x, y, z:
        ``floor((p - low) / size)`` as IEEE float32 division gives it (spconv's), clamped below the upper edge,
        decided by exact comparisons.

        The quotient is only a guess, one cell off at most however the runtime divides; each axis's guess is then
        set right against :func:`cell_thresholds`."""
        axes = []
        for axis, table in enumerate((self.thresholds_x, self.thresholds_y, self.thresholds_z)):
            count = table.shape[0] - 1
            p = xyz[axis]
            guess = torch.floor((p - self.low[axis]) / self.size[axis]).int()
            c = torch.clamp(guess, 0, count - 1)
            c = c + (p >= lookup(table, c + 1)).int() - (p < lookup(table, c)).int()
            axes.append(torch.clamp(c, 0, count - 1))
        return axes

    def _check(self, points: torch.Tensor) -> torch.Tensor:
        c = self.num_features
        if points.ndim != 2 or points.shape[1] < c:
            raise ValueError(f"points must be [N, {c}] (x, y, z, reflectance{', ...' if c > 4 else ''}), "
                             f"got {tuple(points.shape)}")
        return points if points.shape[1] == c else points[:, :c]

    def _gather_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The points each voxel keeps, as spconv's generator keeps them.

        Returns:
            padded (Tensor[N' + 1, C]): the in-range points followed by one zero row.
            picks (Tensor[P, V + 1], int32): row of ``padded`` of the k-th kept point of each voxel (``N'``, the
                zero row, past a voxel's count; column ``V`` collects the points of voxels past the cap).
            coords (Tensor[V, 3], int32): voxel cell ``(z, y, x)``.
        """
        points = self._check(points)
        # Per column, by one Split: the exporter writes ``unbind(1)`` as a Slice per column, which onnxruntime
        # copies element by element. Not .all() over [N, 3] either, which exports as a Cast and a ReduceMin.
        # NaN compares false: dropped here.
        columns = [column.squeeze(1) for column in points.split(1, dim=1)]
        inside = torch.isfinite(columns[3])
        for column in columns[4:]:
            inside = inside & torch.isfinite(column)
        for axis in range(3):
            inside = inside & (columns[axis] >= self.low[axis]) & (columns[axis] < self.high[axis])
        kept = torch.nonzero(inside).squeeze(1)
        points = points.index_select(0, kept)
        num_points = points.shape[0]
        cell_x, cell_y, cell_z = self._cells([lookup(columns[axis], kept) for axis in range(3)])
        size_x, size_y, size_z = self.config.grid_size

        # Compact ids of the occupied bird's-eye columns (a 1600 x 1408 table is small; the 90M-cell 3-D grid is not).
        # A column is first named by its last point (a scatter-max of point + 1), and the points that name one get
        # compact ids: a NonZero over the N points rather than over the 2.25M cells of an occupancy grid (3 ms in
        # onnxruntime at KITTI's full resolution). Which id a column gets is immaterial: voxels are numbered by
        # their first point below. Int32 tables and lookups throughout (``ops.lookup``: several times faster in
        # onnxruntime than int64).
        device = points.device
        order = arange32(0, num_points, device)
        column = cell_y * size_x + cell_x
        last_point = scatter(torch.zeros(size_x * size_y, dtype=torch.int32, device=device), column, order + 1,
                             reduce="amax")
        name = lookup(last_point, column)  # [N]: 1 + the last point of each point's column
        naming = torch.nonzero(name == order + 1).squeeze(1).int()
        column_id = scatter(torch.zeros(num_points + 1, dtype=torch.int32, device=device), naming + 1,
                            arange32(0, naming.shape[0], device))
        slot = lookup(column_id, name) * size_z + cell_z  # one slot per (column, z) voxel
        num_columns = naming.shape[0]

        first = torch.full((num_columns * size_z,), num_points, dtype=torch.int32, device=device)
        first = scatter(first, slot, order, reduce="amin")
        # A point is its voxel's first exactly when it is the minimum of its slot; NonZero then lists the voxels
        # in order of first appearance.
        first_points = torch.nonzero(lookup(first, slot) == order).squeeze(1)[: self.max_voxels].int()
        num_voxels = first_points.shape[0]
        dropped = num_voxels  # id of a spare voxel that collects points of voxels past the cap
        voxel_of_slot = torch.full_like(first, dropped)
        voxel_of_slot = scatter(voxel_of_slot, lookup(slot, first_points), arange32(0, num_voxels, device))
        voxel_of_point = lookup(voxel_of_slot, slot)

        padded = torch.cat([points, points.new_zeros(1, points.shape[1])], dim=0)
        picks = []
        taken = torch.zeros(num_points, dtype=torch.bool, device=device)
        for _ in range(self.config.max_points_per_voxel):
            candidate = torch.where(taken, num_points, order)
            pick = torch.full((num_voxels + 1,), num_points, dtype=torch.int32, device=device)
            pick = scatter(pick, voxel_of_point, candidate, reduce="amin")
            picks.append(pick)
            taken = taken | (lookup(pick, voxel_of_point) == order)
        coords = torch.stack([lookup(cell, first_points) for cell in (cell_z, cell_y, cell_x)], dim=1)
        return padded, torch.stack(picks), coords

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        padded, picks, coords = self._gather_points(points)
        num_points, num_voxels = padded.shape[0] - 1, coords.shape[0]
        sums = padded.new_zeros(num_voxels + 1, padded.shape[1])
        counts = padded.new_zeros(num_voxels + 1)
        for pick in picks:
            sums = sums + padded.index_select(0, pick)
            counts = counts + (pick < num_points).to(padded.dtype)
        features = sums[:num_voxels] / torch.clamp(counts[:num_voxels], min=1.0)[:, None]
        return features, coords


class PillarVoxelizer(Voxelizer):
    """PointPillars' input: each pillar's kept points, decorated as OpenPCDet's ``PillarVFE`` decorates them.

    The points are those :class:`Voxelizer` keeps (its first ``max_points_per_voxel`` in input order, voxels in
    order of first appearance, the same cap), laid out in ``max_points_per_voxel`` slots. Each point gets its
    offset from the mean of its pillar's points (``f_cluster``) and from the pillar's centre (``f_center``);
    slots past the pillar's count are zero in every column, as OpenPCDet's padding mask leaves them.

    Args:
        points (Tensor[N, C]): x, y, z, reflectance (and a timestamp where C = 5).

    Returns:
        features (Tensor[V, P, F]): per slot ``[x, y, z, r(, t)]`` (without ``use_absolute_xyz``: only the
            columns after z), then ``f_cluster`` (3), then ``f_center`` (3), then the range if ``with_distance``.
        coords (Tensor[V, 3], int32): pillar cell ``(z, y, x)``; z is 0 (one cell in height).
    """

    def __init__(self, config: VoxelConfig, num_features: int = 4, use_absolute_xyz: bool = True,
                 with_distance: bool = False):
        super().__init__(config, num_features)
        if config.grid_size[2] != 1:
            raise ValueError(f"pillars are one cell high: voxel z size must span the range, grid {config.grid_size}")
        self.use_absolute_xyz = use_absolute_xyz
        self.with_distance = with_distance
        # OpenPCDet's offsets, python floats as there (x_offset = voxel_x / 2 + x_min), applied in float32.
        self.voxel_sizes = tuple(float(v) for v in config.voxel_size)
        self.offsets = tuple(float(config.voxel_size[i]) / 2 + float(config.point_range[i]) for i in range(3))

    @property
    def out_features(self) -> int:
        own = self.num_features if self.use_absolute_xyz else self.num_features - 3
        return own + 6 + int(self.with_distance)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        padded, picks, coords = self._gather_points(points)
        num_points, num_voxels = padded.shape[0] - 1, coords.shape[0]
        picks = picks[:, :num_voxels]  # [P, V]
        slots = padded.index_select(0, picks.reshape(-1)).reshape(picks.shape[0], num_voxels, padded.shape[1])
        slots = slots.permute(1, 0, 2)  # [V, P, C]; empty slots read the zero row
        real = (picks < num_points).t()  # [V, P]
        counts = real.sum(dim=1).to(padded.dtype)
        xyz = slots[:, :, :3]
        mean = xyz.sum(dim=1, keepdim=True) / counts.view(-1, 1, 1)
        centres = [coords[:, 2 - axis].to(padded.dtype)[:, None] * self.voxel_sizes[axis] + self.offsets[axis]
                   for axis in range(3)]  # coords are (z, y, x)
        f_center = torch.stack([xyz[:, :, axis] - centres[axis] for axis in range(3)], dim=2)
        parts = [slots if self.use_absolute_xyz else slots[:, :, 3:], xyz - mean, f_center]
        if self.with_distance:
            parts.append(torch.linalg.vector_norm(xyz, dim=2, keepdim=True))
        features = torch.cat(parts, dim=2) * real[:, :, None].to(padded.dtype)
        return features, coords
