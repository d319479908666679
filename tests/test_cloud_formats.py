"""The cloud-format registry and its decoders: every variant decodes to the same cloud, and every malformed
header field or row is a CloudFormatError that names it (one named regression test per crash found by fuzzing
the running service)."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from tadp.core import cloud_formats
from tadp.core.cloud_formats import CloudFormatError, CloudTooLarge, CloudUnsupported, DecodeLimits, decode_cloud
from cloud_samples import CLOUD, pcd_header, ply_header, valid_files


def npy_with_header(header: str, body: bytes = b"") -> bytes:
    text = header.encode("latin1")
    text += b" " * (-(10 + len(text) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + body


def test_the_registry_is_one_consistent_table():
    names = [f.name for f in cloud_formats.FORMATS]
    assert names == ["bin", "npy", "pcd", "ply"]
    assert len(set(cloud_formats.suffixes())) == len(cloud_formats.suffixes())
    assert len(set(cloud_formats.media_types())) == len(cloud_formats.media_types())
    for f in cloud_formats.FORMATS:
        assert f.doc and callable(f.read)
        assert cloud_formats.format_for_suffix(f.suffixes[0].upper()) is f
        assert cloud_formats.format_for_media_type(f.media_types[0] + "; charset=binary") is f
    assert cloud_formats.format_for_suffix(".npz") is None and cloud_formats.format_for_media_type("image/png") is None
    with pytest.raises(CloudFormatError, match="unknown point-cloud format 'las'"):
        decode_cloud(b"", "las")


@pytest.mark.parametrize("name", ["bin", "npy", "pcd", "ply"])
def test_every_variant_decodes_to_the_same_cloud(name):
    for data in valid_files()[name]:
        got = decode_cloud(data, name)
        assert got.dtype == np.float32 and got.shape == (3, 4)
        np.testing.assert_allclose(got, CLOUD, rtol=1e-6)


def test_read_cloud_by_suffix(tmp_path):
    for name, files in valid_files().items():
        path = tmp_path / f"cloud.{name}"
        path.write_bytes(files[0])
        np.testing.assert_allclose(cloud_formats.read_cloud(path), CLOUD, rtol=1e-6)
    (tmp_path / "cloud.las").write_bytes(b"LASF")
    with pytest.raises(CloudFormatError, match="unknown point-cloud format '.las'"):
        cloud_formats.read_cloud(tmp_path / "cloud.las")


def test_bin_point_dim_and_limits():
    five = np.concatenate([CLOUD, np.ones((3, 1), np.float32)], axis=1)
    np.testing.assert_array_equal(decode_cloud(five.tobytes(), "bin", DecodeLimits(point_dim=5)), CLOUD)
    with pytest.raises(CloudFormatError, match="not a whole number of points"):
        decode_cloud(b"\0" * 18, "bin")
    with pytest.raises(CloudFormatError, match="point_dim must be an integer between 4 and 64"):
        decode_cloud(b"", "bin", DecodeLimits(point_dim=3))
    with pytest.raises(CloudTooLarge, match="3 points exceed the limit of 2"):
        decode_cloud(CLOUD.tobytes(), "bin", DecodeLimits(max_points=2))


# --- the six crash classes found by fuzzing the running service (issue 18), each pinned by name -------------

@pytest.mark.parametrize("shape", ["('3', 4)", "(3.0, 4)", "(True, 4)", "(None, 4)", "(3j, 4)", "((3,), 4)",
                                   "(3, '4')", "(3, 4.5)", "(3, False)", "[3, 4]", "3", "(-1, 4)", "{3: 4}"])
def test_npy_shape_elements_that_are_not_non_negative_integers(shape):
    data = npy_with_header(f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}", CLOUD.tobytes())
    with pytest.raises(CloudFormatError, match="shape"):
        decode_cloud(data, "npy")


@pytest.mark.parametrize("header, message", [
    ("{'descr': '<f4', 'fortran_order': 'no', 'shape': (3, 4), }", "fortran_order"),
    ("{'descr': ['<f4'], 'fortran_order': False, 'shape': (3, 4), }", "structured"),
    ("{'descr': '<i4', 'fortran_order': False, 'shape': (3, 4), }", "not float32 or float64"),
    ("{'descr': '<f4', 'shape': (3, 4), }", "no fortran_order"),
    ("('<f4', False, (3, 4))", "not a dict"),
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4)", "not a Python literal"),
    ("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), 'x': " + "[" * 2000 + "]" * 2000 + "}",
     "not a Python literal"),
])
def test_npy_header_fields_are_type_checked(header, message):
    with pytest.raises(CloudFormatError, match=message):
        decode_cloud(npy_with_header(header, CLOUD.tobytes()), "npy")


def test_npy_archive_and_pickle_are_refused():
    with pytest.raises(CloudUnsupported, match="npz"):
        decode_cloud(b"PK\x03\x04" + b"\0" * 40, "npy")
    with pytest.raises(CloudFormatError, match="bad magic"):
        decode_cloud(b"\x80\x04\x95" + b"\0" * 50, "npy")


def test_pcd_ascii_rows_shorter_than_the_declared_fields():
    body = b"1 2 3 4\n5 6 7\n8 9 10 11\n"
    with pytest.raises(CloudFormatError, match="PCD ascii row 2 has 3 values, the header declares 4"):
        decode_cloud(pcd_header(n=3, data="ascii") + body, "pcd")
    with pytest.raises(CloudFormatError, match="row 1 has 4 values, the header declares 6"):
        decode_cloud(pcd_header(count="1 1 1 3", n=1, data="ascii") + b"1 2 3 4\n", "pcd")


@pytest.mark.parametrize("count", ["1 1 1 10000000000", "1 1 1 0", "1 1 1 -1", "1 1 1 x"])
def test_pcd_absurd_count(count):
    with pytest.raises(CloudFormatError, match="COUNT"):
        decode_cloud(pcd_header(count=count, n=0), "pcd")


def test_pcd_other_header_faults_name_their_field():
    cases = {
        pcd_header(size="4 4 4", n=1): "differ in length",
        pcd_header(width=5, points=7): "POINTS 7 != WIDTH x HEIGHT",
        pcd_header(width=-2, points=4): "WIDTH must not be negative",
        pcd_header(fields="a b c d", n=1) + b"\0" * 16: "no x, y, z field",
        pcd_header(fields="x x z i", n=1) + b"\0" * 16: "PCD field 'x' is declared twice",
        pcd_header(type_="F F F Q", n=1): "TYPE Q with SIZE 4",
        pcd_header(n=1000) + b"\0" * 100: "declares 16000 bytes",
        pcd_header(data="lzma", n=1) + b"\0" * 16: "DATA 'lzma'",
        b"VERSION 0.7\nFIELDS x y z\n": "ends before DATA",
        pcd_header(n=1).replace(b"WIDTH 1", b"WIDTH 1 2"): "WIDTH must be one integer",
        pcd_header(n=1).replace(b"POINTS 1", b"POINTS 1\nPOINTS 1"): "repeats POINTS",
    }
    for data, message in cases.items():
        with pytest.raises(CloudFormatError, match=message):
            decode_cloud(data, "pcd")


def test_pcd_padding_fields_may_repeat():
    header = pcd_header(fields="x y z _ _", size="4 4 4 4 4", type_="F F F F F", count="1 1 1 1 1", n=3)
    body = np.concatenate([CLOUD[:, :3], np.zeros((3, 2), np.float32)], axis=1).tobytes()
    got = decode_cloud(header + body, "pcd")
    np.testing.assert_array_equal(got[:, :3], CLOUD[:, :3])
    assert not got[:, 3].any()


def test_pcd_compressed_inflating_past_the_limit_is_too_large():
    n = 300_000
    data = pcd_header(data="binary_compressed", n=n) + struct.pack("<II", 10, n * 16) + b"\0" * 10
    with pytest.raises(CloudTooLarge, match="inflates to 4800000 bytes"):
        decode_cloud(data, "pcd", DecodeLimits(max_bytes=4 << 20))


def test_ply_repeated_vertex_property():
    header = ply_header(3, properties=("float x", "float y", "float z", "float x"))
    with pytest.raises(CloudFormatError, match="PLY vertex property 'x' is declared twice"):
        decode_cloud(header + CLOUD.tobytes(), "ply")
    header = ply_header(3, properties=("float x", "float y", "float z", "float X"))
    with pytest.raises(CloudFormatError, match="declared twice"):
        decode_cloud(header + CLOUD.tobytes(), "ply")


def test_ply_other_header_faults_name_their_field():
    cases = {
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n": "no end_header",
        ply_header(1, "binary_middle_endian"): "format 'binary_middle_endian'",
        ply_header(1).replace(b"element vertex 1", b"element vertex lots"): "vertex count 'lots'",
        ply_header(1).replace(b"element vertex 1", b"element vertex -1"): "negative",
        ply_header(1, properties=("list uchar int x",)): "unsupported PLY vertex property",
        ply_header(1, properties=("float a", "float b", "float c")) + b"\0" * 12: "no x, y, z field",
        ply_header(1, properties=()) + b"": "no x, y, z field",
        ply_header(1000) + b"\0" * 12: "declares 16000 bytes",
        ply_header(2, "ascii") + b"1 2 3 4\n5 6\n": "PLY ascii row 2 has 2 values",
        b"ply\nformat ascii 1.0\nelement face 2\nelement vertex 1\nproperty float x\nend_header\n": "before 'vertex'",
        b"plyformat ascii\nend_header\n": "no 'ply' magic",
    }
    for data, message in cases.items():
        with pytest.raises(CloudFormatError, match=message):
            decode_cloud(data, "ply")
    # end_header as the last bytes, without a newline: a header with an empty body, not the header as a body.
    with pytest.raises(CloudFormatError, match="declares 16 bytes of vertices, body holds 0"):
        decode_cloud(ply_header(1).rstrip(b"\n"), "ply")


def test_empty_clouds_are_clouds():
    assert decode_cloud(b"", "bin").shape == (0, 4)
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((0, 4), np.float32))
    assert decode_cloud(buffer.getvalue(), "npy").shape == (0, 4)
    assert decode_cloud(pcd_header(n=0), "pcd").shape == (0, 4)
    assert decode_cloud(ply_header(0), "ply").shape == (0, 4)
