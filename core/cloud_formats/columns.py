"""Named columns of a decoded cloud -> the ``[N, 4]`` float32 array every decoder returns."""

from __future__ import annotations

import numpy as np

from .errors import CloudFormatError

__all__ = ["INTENSITY_NAMES", "xyzi", "check_unique"]

INTENSITY_NAMES = ("intensity", "reflectance", "remission", "scalar_intensity", "i")


def check_unique(names: list[str], what: str, ignore: tuple[str, ...] = ()) -> None:
    """Refuse a header that names one column twice (which one would be x?)."""
    seen = set()
    for name in names:
        if name in seen and name not in ignore:
            raise CloudFormatError(f"{what} {name!r} is declared twice")
        seen.add(name)


def xyzi(columns: dict[str, np.ndarray], count: int, extra: tuple[str, ...] = ()) -> np.ndarray:
    """``[count, 4 + len(extra)]`` float32: x, y, z, the first intensity-like column (0 when there is none), then
    the fields named in ``extra`` (each required)."""
    missing = [c for c in ("x", "y", "z", *extra) if c not in columns]
    if missing:
        raise CloudFormatError(f"the cloud has no {', '.join(missing)} field")
    intensity = next((columns[n] for n in INTENSITY_NAMES if n in columns), None)
    out = np.zeros((count, 4 + len(extra)), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes inf, as numpy casts
        for k, name in enumerate("xyz"):
            out[:, k] = columns[name]
        if intensity is not None:
            out[:, 3] = intensity
        for k, name in enumerate(extra):
            out[:, 4 + k] = columns[name]
    return out
