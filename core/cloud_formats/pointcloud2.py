"""ROS ``sensor_msgs/PointCloud2`` bodies -> the ``[N, 4]`` float32 cloud (x, y, z, reflectance 0-1).

The layout is read from the message, never assumed: each field's name, byte offset, datatype and count; the
point and row steps (padding between points and at row ends); the byte order; and ``is_dense: false`` clouds,
whose invalid points are NaN and are dropped here (they are the sensor's "no return", not data).

The model reads KITTI's reflectance, 0-1. Drivers publish intensity in their own scale: uint8 0-255, uint16
0-65535, float32 0-1 or 0-255 (Velodyne's ROS driver). :func:`intensity_divisor` is the rule of
``--intensity-scale auto``: an integer field is divided by its type's largest value; a float field is kept when
it lies within 0-1, else divided by 255, or by 65535 when it passes 255. A number instead multiplies the raw
values (``0.00392`` for a float 0-255 sensor), the same on every message.

This module needs only numpy: reading the bag (rosbags) is :mod:`tadp.runtime.bags`'s work.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .columns import INTENSITY_NAMES
from .errors import CloudFormatError, DecodeLimits

__all__ = ["DATATYPES", "PointField", "PointCloud2Layout", "decode_pointcloud2", "intensity_divisor",
           "encode_pointcloud2"]

# sensor_msgs/PointField datatype constants -> numpy kinds (byte order is the message's).
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass(frozen=True)
class PointField:
    """One ``sensor_msgs/PointField``: ``datatype`` is ROS's constant (1 INT8 ... 7 FLOAT32, 8 FLOAT64)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True)
class PointCloud2Layout:
    """The layout fields of a ``sensor_msgs/PointCloud2`` (everything but ``header`` and ``data``)."""

    fields: tuple[PointField, ...]
    width: int
    height: int = 1
    point_step: int = 16
    row_step: int | None = None  # None: width * point_step
    is_bigendian: bool = False
    is_dense: bool = True

    @classmethod
    def of_message(cls, message) -> "PointCloud2Layout":
        """The layout of a deserialised message (rosbags' dataclass or anything with the same attributes)."""
        return cls(tuple(PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count))
                         for f in message.fields),
                   int(message.width), int(message.height), int(message.point_step), int(message.row_step),
                   bool(message.is_bigendian), bool(message.is_dense))


def _field_dtype(field: PointField, big_endian: bool) -> np.dtype:
    kind = DATATYPES.get(field.datatype)
    if kind is None:
        raise CloudFormatError(f"field {field.name!r} has datatype {field.datatype}, not one of PointField's 1-8")
    return np.dtype(("<" if not big_endian else ">") + kind)


def intensity_divisor(dtype: np.dtype, values: np.ndarray) -> float:
    """What ``--intensity-scale auto`` divides a raw intensity field of ``dtype`` by (see the module's text)."""
    if dtype.kind in "iu":
        return float(np.iinfo(dtype).max)
    finite = values[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    return 1.0 if top <= 1.0 else 255.0 if top <= 255.0 else 65535.0


def decode_pointcloud2(layout: PointCloud2Layout, data: bytes | memoryview | np.ndarray,
                       intensity_scale: float | str = "auto", limits: DecodeLimits = DecodeLimits()
                       ) -> tuple[np.ndarray, dict]:
    """Decode one PointCloud2 body.

    Returns:
        points (ndarray[N, 4 + len(limits.extra_columns)] float32): x, y, z, reflectance, then the extra fields,
            the points with a non-finite x, y or z left out.
        info (dict): ``points_in_message`` (width x height), ``invalid_points`` (left out),
            ``intensity_field`` (its name, or None: reflectance 0) and ``intensity_multiplier`` (what the raw
            values were multiplied by).

    Raises:
        CloudFormatError: a field outside the point, a row or body shorter than declared, an unknown datatype,
            no x, y or z field, a limit passed.
    """
    buffer = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    width, height, step = layout.width, layout.height, layout.point_step
    row_step = layout.row_step if layout.row_step is not None else width * step
    if width < 0 or height < 0 or step <= 0 and width * height > 0:
        raise CloudFormatError(f"width {width}, height {height} and point_step {step} describe no cloud")
    count = width * height
    limits.check_points(count)
    if row_step < width * step:
        raise CloudFormatError(f"row_step {row_step} is shorter than width {width} x point_step {step}")
    if height and len(buffer) < (height - 1) * row_step + width * step:
        raise CloudFormatError(f"data has {len(buffer)} bytes; {height} rows of row_step {row_step} "
                               f"({width} points of {step} bytes each) need {(height - 1) * row_step + width * step}")
    by_name: dict[str, PointField] = {}
    for field in layout.fields:
        size = _field_dtype(field, layout.is_bigendian).itemsize * max(field.count, 1)
        if field.offset < 0 or field.offset + size > step:
            raise CloudFormatError(f"field {field.name!r} (offset {field.offset}, {size} bytes) lies outside "
                                   f"the point_step of {step} bytes")
        by_name.setdefault(field.name, field)
    wanted = ("x", "y", "z", *limits.extra_columns)
    missing = [n for n in wanted if n not in by_name]
    if missing:
        raise CloudFormatError(f"the PointCloud2 has no {', '.join(missing)} field "
                               f"(it has {', '.join(by_name) or 'none'})")
    if count == 0:
        rows = np.zeros((0, step), dtype=np.uint8)
    else:
        # Rows of row_step bytes, each holding width points of point_step bytes (the rest of a row is padding).
        padded = np.zeros(height * row_step, dtype=np.uint8)
        padded[: min(len(buffer), height * row_step)] = buffer[: height * row_step]
        rows = padded.reshape(height, row_step)[:, : width * step].reshape(count, step)

    def column(field: PointField) -> np.ndarray:
        dtype = _field_dtype(field, layout.is_bigendian)
        raw = np.ascontiguousarray(rows[:, field.offset: field.offset + dtype.itemsize])
        return raw.view(dtype).reshape(count)

    intensity_name = next((n for n in INTENSITY_NAMES if n in by_name), None)
    out = np.zeros((count, 4 + len(limits.extra_columns)), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for k, name in enumerate("xyz"):
            out[:, k] = column(by_name[name])
        multiplier = 0.0
        if intensity_name is not None:
            field = by_name[intensity_name]
            raw = column(field).astype(np.float64)
            if intensity_scale == "auto":
                multiplier = 1.0 / intensity_divisor(_field_dtype(field, layout.is_bigendian), raw)
            else:
                multiplier = float(intensity_scale)
            out[:, 3] = raw * multiplier
        for k, name in enumerate(limits.extra_columns):
            out[:, 4 + k] = column(by_name[name])
    valid = np.isfinite(out[:, :3]).all(axis=1)
    invalid = int(count - np.count_nonzero(valid))
    info = {"points_in_message": count, "invalid_points": invalid, "intensity_field": intensity_name,
            "intensity_multiplier": multiplier}
    return (out[valid] if invalid else out), info


def encode_pointcloud2(columns: dict[str, np.ndarray], datatypes: dict[str, int], *, point_step: int | None = None,
                       offsets: dict[str, int] | None = None, width: int | None = None, height: int = 1,
                       row_padding: int = 0, big_endian: bool = False) -> tuple[PointCloud2Layout, bytes]:
    """The inverse, for writing bags: ``columns`` (``{name: values[N]}``) laid out with the given ROS
    ``datatypes``, packed in order unless ``offsets`` are given, in ``height`` rows of ``width`` points each
    followed by ``row_padding`` zero bytes. Returns the layout and the ``data`` bytes."""
    names: Sequence[str] = list(columns)
    count = len(next(iter(columns.values()))) if columns else 0
    width = count // height if width is None else width
    if width * height != count:
        raise ValueError(f"{count} points do not fill {height} rows of {width}")
    dtypes = {n: _field_dtype(PointField(n, 0, datatypes[n]), big_endian) for n in names}
    if offsets is None:
        offsets, cursor = {}, 0
        for n in names:
            offsets[n] = cursor
            cursor += dtypes[n].itemsize
    step = point_step if point_step is not None else max(offsets[n] + dtypes[n].itemsize for n in names)
    record = np.zeros((count, step), dtype=np.uint8)
    for n in names:
        values = np.asarray(columns[n]).astype(dtypes[n])
        record[:, offsets[n]: offsets[n] + dtypes[n].itemsize] = values.view(np.uint8).reshape(count, -1)
    row_step = width * step + row_padding
    rows = np.zeros((height, row_step), dtype=np.uint8)
    rows[:, : width * step] = record.reshape(height, width * step)
    layout = PointCloud2Layout(tuple(PointField(n, offsets[n], datatypes[n]) for n in names), width, height, step,
                               row_step, big_endian, True)
    return layout, rows.tobytes()
