"""KITTI ``.bin``: headerless little-endian float32, ``point_dim`` values per point."""

from __future__ import annotations

import numpy as np

from .errors import MAX_POINT_DIM, CloudFormatError, DecodeLimits

__all__ = ["read_bin"]


def read_bin(data: bytes, limits: DecodeLimits = DecodeLimits()) -> np.ndarray:
    """``[N, C]`` float32 (C = ``limits.columns``, 4 unless the model reads more) from ``N * point_dim`` float32
    values; columns past those are dropped."""
    point_dim = limits.point_dim
    if isinstance(point_dim, bool) or not isinstance(point_dim, int) or not 4 <= point_dim <= MAX_POINT_DIM:
        raise CloudFormatError(f"point_dim must be an integer between 4 and {MAX_POINT_DIM}, got {point_dim!r}")
    if len(data) % (4 * point_dim):
        raise CloudFormatError(f"body of {len(data)} bytes is not a whole number of points of {point_dim} "
                               f"float32 values ({4 * point_dim} bytes each)")
    if point_dim < limits.columns:
        raise CloudFormatError(f"the model reads {limits.columns} values per point (x, y, z, intensity, "
                               f"{', '.join(limits.extra_columns)}): point_dim must be at least {limits.columns}, "
                               f"got {point_dim}")
    limits.check_points(len(data) // (4 * point_dim))
    return np.frombuffer(data, dtype="<f4").reshape(-1, point_dim)[:, :limits.columns].astype(np.float32)
