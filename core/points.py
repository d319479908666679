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


def as_points(points) -> np.ndarray:
    """``[N, >= 4]`` numbers -> contiguous float32 ``[N, 4]`` (x, y, z, intensity; extra columns such as ring
    or time are dropped)."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 4:
        raise InputError(f"points must be [N, 4] (x, y, z, reflectance) or wider, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"points must be numbers, got dtype {array.dtype}")
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(array[:, :4], dtype=np.float32)


def prepare_points(points) -> tuple[np.ndarray, int]:
    """``(cloud [M, 4] float32 of the finite points, number dropped)`` for any ``[N, >= 4]`` array."""
    cloud = as_points(points)
    finite = np.isfinite(cloud).all(axis=1)
    dropped = int(len(cloud) - np.count_nonzero(finite))
    return (cloud[finite] if dropped else cloud), dropped
