"""What a cloud must be before it reaches a backend, and the one place that decides about non-finite points.

Policy: a point with a NaN or infinite coordinate or intensity is dropped before inference and counted
(``num_points_dropped``). The exported graph also drops such points itself (so a raw onnxruntime user is safe,
and parity covers NaN clouds), which makes the two paths agree: dropping first changes no box.
"""

from __future__ import annotations

import numpy as np

__all__ = ["InputError", "as_points", "prepare_points"]


class InputError(ValueError):
    """The points are not a ``[N, >= 4]`` array of numbers."""


def as_points(points, columns: int = 4) -> np.ndarray:
    """``[N, >= columns]`` numbers -> contiguous float32 ``[N, columns]`` (x, y, z, intensity, then what the model
    reads after them, such as a timestamp; further columns such as ring are dropped)."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < columns:
        raise InputError(f"points must be [N, {columns}] (x, y, z, reflectance{', ...' if columns > 4 else ''}) or "
                         f"wider, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"points must be numbers, got dtype {array.dtype}")
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(array[:, :columns], dtype=np.float32)


def prepare_points(points, columns: int = 4) -> tuple[np.ndarray, int]:
    """``(cloud [M, columns] float32 of the finite points, number dropped)`` for any ``[N, >= columns]`` array."""
    cloud = as_points(points, columns)
    finite = np.isfinite(cloud).all(axis=1)
    dropped = int(len(cloud) - np.count_nonzero(finite))
    return (cloud[finite] if dropped else cloud), dropped
