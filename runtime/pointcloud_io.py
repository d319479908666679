"""Reading point clouds: KITTI ``.bin`` (float32 rows), ``.npy``; PCD and PLY come with the service."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_cloud", "CloudFormatError"]


class CloudFormatError(ValueError):
    """The bytes are not a point cloud of the announced format."""


def read_bin(data: bytes, point_dim: int = 4) -> np.ndarray:
    if point_dim < 4:
        raise CloudFormatError(f"point_dim must be >= 4 (x, y, z, reflectance), got {point_dim}")
    if len(data) % (4 * point_dim):
        raise CloudFormatError(f"{len(data)} bytes is not a whole number of points of {point_dim} float32 values")
    return np.frombuffer(data, dtype="<f4").reshape(-1, point_dim)[:, :4].copy()


def read_cloud(path: str | Path, point_dim: int = 4) -> np.ndarray:
    """``[N, 4]`` float32 from a file, by its extension."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_bin(path.read_bytes(), point_dim)
    if suffix == ".npy":
        array = np.load(path, allow_pickle=False)
        if array.ndim != 2 or array.shape[1] < 4:
            raise CloudFormatError(f"{path}: a .npy cloud is [N, >= 4], got shape {array.shape}")
        return np.ascontiguousarray(array[:, :4], dtype=np.float32)
    raise CloudFormatError(f"{path}: unknown point-cloud format {suffix!r} (use .bin, .npy, .pcd or .ply)")
