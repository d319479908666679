"""Point-cloud formats: one table, one reader each.

The table is the single source of truth: the service's accepted media types, its OpenAPI request-body
documentation and error messages, and the CLI's help are derived from it. Adding a format is one
:class:`CloudFormat` entry and one reader ``(bytes, DecodeLimits) -> ndarray[N, 4] float32``.

Every reader checks declared sizes against the bytes present *before* allocating (a 200-byte header can
declare terabytes), never unpickles, and raises :class:`CloudFormatError` (or a subclass) for any malformed
input, never another exception. The output is always ``[N, 4]`` float32: x, y, z and intensity (0 when the
cloud has none). Non-finite values pass through; :func:`tadp.core.points.prepare_points` decides about them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import MAX_POINT_DIM, CloudFormatError, CloudTooLarge, CloudUnsupported, DecodeLimits
from .npy import read_npy
from .pcd import read_pcd
from .ply import read_ply
from .raw_bin import read_bin

__all__ = ["CloudFormat", "FORMATS", "CloudFormatError", "CloudTooLarge", "CloudUnsupported", "DecodeLimits",
           "MAX_POINT_DIM", "format_named", "format_for_suffix", "format_for_media_type", "media_types",
           "suffixes", "decode_cloud", "read_cloud"]


@dataclass(frozen=True)
class CloudFormat:
    """One point-cloud format: ``media_types[0]`` is the one the docs name; ``read`` decodes a whole body."""

    name: str
    suffixes: tuple[str, ...]
    media_types: tuple[str, ...]
    read: Callable[[bytes, DecodeLimits], np.ndarray]
    doc: str


FORMATS: tuple[CloudFormat, ...] = (
    CloudFormat("bin", (".bin",), ("application/octet-stream",), read_bin,
                "little-endian float32, point_dim values per point (KITTI velodyne)"),
    CloudFormat("npy", (".npy",), ("application/x-npy", "application/npy"), read_npy,
                ".npy array [N, >= 4], float32 or float64 (never unpickled)"),
    CloudFormat("pcd", (".pcd",), ("application/x-pcd", "application/pcd", "text/x-pcd"), read_pcd,
                "PCD ascii / binary / binary_compressed; fields x, y, z and intensity when present"),
    CloudFormat("ply", (".ply",), ("application/x-ply", "application/ply", "text/x-ply"), read_ply,
                "PLY ascii / binary (little or big endian); vertex x, y, z and intensity when present"),
)


def suffixes() -> list[str]:
    return [s for f in FORMATS for s in f.suffixes]


def media_types() -> list[str]:
    return [m for f in FORMATS for m in f.media_types]


def format_named(name: str) -> CloudFormat:
    for f in FORMATS:
        if f.name == name:
            return f
    raise CloudFormatError(f"unknown point-cloud format {name!r} (known: {', '.join(f.name for f in FORMATS)})")


def format_for_suffix(suffix: str) -> CloudFormat | None:
    suffix = suffix.lower()
    return next((f for f in FORMATS if suffix in f.suffixes), None)


def format_for_media_type(media_type: str) -> CloudFormat | None:
    media_type = media_type.split(";")[0].strip().lower()
    return next((f for f in FORMATS if media_type in f.media_types), None)


def decode_cloud(data: bytes, kind: str | CloudFormat, limits: DecodeLimits = DecodeLimits()) -> np.ndarray:
    """Bytes of format ``kind`` (a name from :data:`FORMATS` or the entry) -> ``[N, 4]`` float32."""
    fmt = format_named(kind) if isinstance(kind, str) else kind
    return fmt.read(data, limits)


def read_cloud(path: str | Path, point_dim: int = 4, extra_columns: tuple[str, ...] = ()) -> np.ndarray:
    """``[N, 4 + len(extra_columns)]`` float32 from a file, by its suffix (see :data:`FORMATS`)."""
    path = Path(path)
    fmt = format_for_suffix(path.suffix)
    if fmt is None:
        raise CloudFormatError(f"{path}: unknown point-cloud format {path.suffix!r} (use {', '.join(suffixes())})")
    return fmt.read(path.read_bytes(), DecodeLimits(point_dim=point_dim, extra_columns=tuple(extra_columns)))
