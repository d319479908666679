"""The PointCloud2 decoder against clouds laid out by hand: every datatype, offsets with padding, row padding,
big-endian bodies, NaN points of non-dense clouds, the intensity rule, and malformed layouts."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from tadp.core.cloud_formats import CloudFormatError, DecodeLimits
from tadp.core.cloud_formats.pointcloud2 import (PointCloud2Layout, PointField, decode_pointcloud2,
                                                 encode_pointcloud2, intensity_divisor)

_STRUCT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def _pack_by_hand(rows, fields, point_step, big_endian, row_padding=0, width=None):
    """The reference: each point written with struct at its field offsets, each row padded."""
    order = ">" if big_endian else "<"
    width = width or len(rows)
    out = bytearray()
    for start in range(0, len(rows), width):
        for values in rows[start:start + width]:
            point = bytearray(point_step)
            for field, value in zip(fields, values):
                struct.pack_into(order + _STRUCT[field.datatype], point, field.offset, value)
            out += point
        out += bytes(row_padding)
    return bytes(out)


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("xyz_type,intensity_type", [(7, 7), (8, 2), (7, 4), (8, 8), (7, 3), (7, 6)])
def test_every_datatype_offset_and_byte_order(xyz_type, intensity_type, big_endian):
    rng = np.random.default_rng(xyz_type * 10 + intensity_type)
    size = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
    # x, y, z with a 3-byte gap after z, intensity, then 5 bytes of padding per point.
    xs = size[xyz_type]
    fields = [PointField("x", 0, xyz_type), PointField("y", xs, xyz_type), PointField("z", 2 * xs, xyz_type),
              PointField("intensity", 3 * xs + 3, intensity_type)]
    step = 3 * xs + 3 + size[intensity_type] + 5
    top = {1: 127, 2: 255, 3: 32767, 4: 65535, 6: 4_294_967_295}.get(intensity_type)  # the type's largest
    rows = []
    for _ in range(37):
        xyz = rng.uniform(-50, 50, 3)
        raw = int(rng.integers(0, top + 1)) if top else float(rng.uniform(0, 1))
        rows.append((*xyz, raw))
    data = _pack_by_hand(rows, fields, step, big_endian)
    layout = PointCloud2Layout(tuple(fields), width=37, point_step=step, is_bigendian=big_endian)
    points, info = decode_pointcloud2(layout, data)
    expected_xyz = np.array([r[:3] for r in rows], dtype=np.float64)
    np.testing.assert_allclose(points[:, :3], expected_xyz.astype(np.float32), rtol=1e-6)
    raw = np.array([r[3] for r in rows], dtype=np.float64)
    divisor = float(top) if top else 1.0
    np.testing.assert_allclose(points[:, 3], (raw / divisor).astype(np.float32), rtol=1e-6)
    assert info["intensity_field"] == "intensity" and info["invalid_points"] == 0


def test_rows_with_padding_and_height():
    fields = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7), PointField("intensity", 12, 7)]
    rows = [(float(k), -float(k), 0.5 * k, 0.01 * k) for k in range(12)]
    data = _pack_by_hand(rows, fields, 16, False, row_padding=7, width=4)
    layout = PointCloud2Layout(tuple(fields), width=4, height=3, point_step=16, row_step=4 * 16 + 7)
    points, info = decode_pointcloud2(layout, data)
    np.testing.assert_allclose(points, np.array(rows, dtype=np.float32))
    assert info["points_in_message"] == 12


def test_non_dense_nan_points_are_left_out_and_counted():
    xyz = np.array([[1, 2, 3], [np.nan, np.nan, np.nan], [4, 5, 6], [7, np.nan, 1]], dtype=np.float32)
    layout, data = encode_pointcloud2({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, {"x": 7, "y": 7, "z": 7})
    points, info = decode_pointcloud2(layout, data)
    np.testing.assert_array_equal(points[:, :3], xyz[[0, 2]])
    assert info["invalid_points"] == 2 and info["intensity_field"] is None
    assert (points[:, 3] == 0).all()  # no intensity field: reflectance 0


def test_intensity_rule():
    assert intensity_divisor(np.dtype("u1"), np.array([3])) == 255
    assert intensity_divisor(np.dtype(">u2"), np.array([3])) == 65535
    assert intensity_divisor(np.dtype("f4"), np.array([0.0, 0.99, 1.0])) == 1  # already 0-1
    assert intensity_divisor(np.dtype("f4"), np.array([0.0, 1.5, 255.0])) == 255  # Velodyne's ROS driver
    assert intensity_divisor(np.dtype("f4"), np.array([0.0, 256.0])) == 65535
    assert intensity_divisor(np.dtype("f4"), np.array([np.nan])) == 1
    layout, data = encode_pointcloud2({"x": [1.0], "y": [2.0], "z": [3.0], "intensity": [200.0]},
                                      {"x": 7, "y": 7, "z": 7, "intensity": 7})
    assert decode_pointcloud2(layout, data)[0][0, 3] == pytest.approx(200 / 255)
    assert decode_pointcloud2(layout, data, intensity_scale=0.5)[0][0, 3] == 100  # an explicit factor wins


def test_other_intensity_names_and_extra_columns():
    layout, data = encode_pointcloud2({"x": [1.0], "y": [2.0], "z": [3.0], "reflectance": [0.25], "time": [0.1]},
                                      {"x": 7, "y": 7, "z": 7, "reflectance": 7, "time": 7})
    points, info = decode_pointcloud2(layout, data, limits=DecodeLimits(extra_columns=("time",)))
    np.testing.assert_allclose(points, [[1, 2, 3, 0.25, 0.1]], rtol=1e-6)
    assert info["intensity_field"] == "reflectance"


def test_empty_cloud():
    fields = (PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7))
    points, info = decode_pointcloud2(PointCloud2Layout(fields, width=0, point_step=12), b"")
    assert points.shape == (0, 4) and info["points_in_message"] == 0


@pytest.mark.parametrize("layout,data,message", [
    (PointCloud2Layout((PointField("x", 0, 7), PointField("y", 4, 7)), 1, point_step=8), bytes(8), "no z"),
    (PointCloud2Layout((PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)), 2, point_step=12),
     bytes(20), "need 24"),
    (PointCloud2Layout((PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 10, 7)), 1, point_step=12),
     bytes(12), "outside the point_step"),
    (PointCloud2Layout((PointField("x", 0, 9), PointField("y", 4, 7), PointField("z", 8, 7)), 1, point_step=12),
     bytes(12), "datatype 9"),
    (PointCloud2Layout((PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)), 4, point_step=12,
                       row_step=40), bytes(48), "row_step 40"),
])
def test_malformed_layouts_are_refused_with_the_reason(layout, data, message):
    with pytest.raises(CloudFormatError, match=message):
        decode_pointcloud2(layout, data)


def test_point_limit_before_allocating():
    fields = (PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7))
    layout = PointCloud2Layout(fields, width=10**9, point_step=12)
    with pytest.raises(CloudFormatError, match="exceed the limit"):
        decode_pointcloud2(layout, b"", limits=DecodeLimits(max_points=1000))
    with pytest.raises(CloudFormatError, match="data has 0 bytes"):
        decode_pointcloud2(layout, b"")
