"""Point-cloud decoding from bytes: KITTI ``.bin`` (float32 rows), ``.npy``, PCD (ascii, binary,
binary_compressed) and PLY (ascii, binary little/big endian).

Every decoder checks declared sizes against the bytes present *before* allocating (a 200-byte header can
declare terabytes), never unpickles, and raises :class:`CloudFormatError` (or :class:`CloudTooLarge`) with a
message that says what is wrong. Output is always ``[N, 4]`` float32: x, y, z and intensity (0 when the cloud
has none)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

__all__ = ["CloudFormatError", "CloudTooLarge", "CloudUnsupported", "read_bin", "read_npy", "read_pcd", "read_ply", "read_cloud",
           "decode_cloud", "FORMATS"]

INTENSITY_NAMES = ("intensity", "reflectance", "remission", "scalar_intensity", "i")


class CloudFormatError(ValueError):
    """The bytes are not a point cloud of the announced format."""


class CloudUnsupported(CloudFormatError):
    """A recognised format that is not a single point cloud (an .npz archive, say)."""


class CloudTooLarge(CloudFormatError):
    """The cloud (declared or decompressed) exceeds the configured byte or point limit."""


def _check_points(count: int, max_points: int | None) -> None:
    if max_points is not None and count > max_points:
        raise CloudTooLarge(f"{count} points exceed the limit of {max_points}")


def read_bin(data: bytes, point_dim: int = 4, max_points: int | None = None) -> np.ndarray:
    """Little-endian float32, ``point_dim`` values per point; the first four are used."""
    if not 4 <= point_dim <= 64:
        raise CloudFormatError(f"point_dim must be between 4 and 64, got {point_dim}")
    if len(data) % (4 * point_dim):
        raise CloudFormatError(f"body of {len(data)} bytes is not a whole number of points of {point_dim} "
                               f"float32 values ({4 * point_dim} bytes each)")
    _check_points(len(data) // (4 * point_dim), max_points)
    return np.frombuffer(data, dtype="<f4").reshape(-1, point_dim)[:, :4].astype(np.float32)


def read_npy(data: bytes, max_points: int | None = None) -> np.ndarray:
    """A ``.npy`` array ``[N, >= 4]`` of float32 or float64; the header is parsed by hand (no pickle)."""
    if data[:6] != b"\x93NUMPY":
        if data[:2] == b"PK":
            raise CloudUnsupported("this is an .npz archive; send one .npy array")
        raise CloudFormatError("not an .npy file (bad magic)")
    if len(data) < 10:
        raise CloudFormatError("truncated .npy header")
    major = data[6]
    if major == 1:
        header_len, start = int.from_bytes(data[8:10], "little"), 10
    elif major in (2, 3):
        header_len, start = int.from_bytes(data[8:12], "little"), 12
    else:
        raise CloudFormatError(f"unsupported .npy version {major}")
    if len(data) < start + header_len:
        raise CloudFormatError("truncated .npy header")
    try:
        header = ast.literal_eval(data[start:start + header_len].decode("latin1"))
        descr, fortran, shape = header["descr"], header["fortran_order"], tuple(header["shape"])
    except (ValueError, SyntaxError, KeyError, TypeError):
        raise CloudFormatError("malformed .npy header") from None
    if not isinstance(descr, str):
        raise CloudFormatError("structured .npy arrays are not supported; send a plain [N, 4] float array")
    dtype = np.dtype(descr) if descr[:1] in "<>|=" and descr[1:] in ("f4", "f8") else None
    if dtype is None:
        raise CloudFormatError(f".npy dtype {descr!r} is not float32 or float64 (object arrays are refused)")
    if len(shape) != 2 or shape[1] < 4 or shape[1] > 64 or shape[0] < 0:
        raise CloudFormatError(f".npy shape {shape} is not [N, >= 4]")
    _check_points(shape[0], max_points)
    offset = start + header_len
    expected = shape[0] * shape[1] * dtype.itemsize
    if len(data) - offset < expected:
        raise CloudFormatError(f".npy header declares {expected} bytes of data but the body holds "
                               f"{len(data) - offset}")
    array = np.frombuffer(data, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    array = array.reshape(shape[::-1]).T if fortran else array.reshape(shape)
    return np.ascontiguousarray(array[:, :4], dtype=np.float32)


def _lzf_decompress(data: bytes, expected: int) -> bytes:
    """LZF (liblzf) decompression, refusing to produce more than ``expected`` bytes."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n or len(out) + length > expected:
                raise CloudFormatError("corrupt binary_compressed PCD data")
            out += data[i:i + length]
            i += length
        else:  # back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise CloudFormatError("corrupt binary_compressed PCD data")
                length += data[i]
                i += 1
            if i >= n:
                raise CloudFormatError("corrupt binary_compressed PCD data")
            ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            length += 2
            if ref < 0 or len(out) + length > expected:
                raise CloudFormatError("corrupt binary_compressed PCD data")
            for k in range(length):  # may overlap itself
                out.append(out[ref + k])
    if len(out) != expected:
        raise CloudFormatError(f"binary_compressed PCD inflates to {len(out)} bytes, header says {expected}")
    return bytes(out)


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _xyzi(columns: dict[str, np.ndarray], count: int) -> np.ndarray:
    missing = [c for c in "xyz" if c not in columns]
    if missing:
        raise CloudFormatError(f"the cloud has no {', '.join(missing)} field")
    intensity = next((columns[n] for n in INTENSITY_NAMES if n in columns), None)
    out = np.zeros((count, 4), dtype=np.float32)
    for k, name in enumerate("xyz"):
        out[:, k] = columns[name]
    if intensity is not None:
        out[:, 3] = intensity
    return out


def read_pcd(data: bytes, max_points: int | None = None, max_bytes: int | None = None) -> np.ndarray:
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise CloudFormatError("PCD header ends before DATA")
        line = data[offset:end].decode("ascii", "replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
        if len(header) > 32:
            raise CloudFormatError("PCD header too long")
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [str(width * height)])[0])
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise CloudFormatError("PCD header lacks FIELDS, SIZE, TYPE, WIDTH or DATA, or has non-numbers") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise CloudFormatError(f"PCD FIELDS ({len(fields)}), SIZE ({len(sizes)}), TYPE ({len(types)}) and COUNT "
                               f"({len(counts)}) differ in length")
    if points != width * height or points < 0:
        raise CloudFormatError(f"PCD POINTS {points} != WIDTH x HEIGHT ({width} x {height})")
    if any(c < 1 for c in counts) or any((t.upper(), s) not in _PCD_TYPES for t, s in zip(types, sizes)):
        raise CloudFormatError("PCD has an unsupported TYPE/SIZE or COUNT")
    _check_points(points, max_points)
    names = [f.lower() for f in fields]
    dtypes = [np.dtype("<" + _PCD_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes)]
    point_size = sum(s * c for s, c in zip(sizes, counts))
    body = data[offset:]
    if kind == "ascii":
        rows = body.decode("ascii", "replace").split("\n")
        rows = [r for r in rows if r.strip()]
        if len(rows) < points:
            raise CloudFormatError(f"PCD declares {points} points but the body has {len(rows)} lines")
        try:
            table = np.array([r.split()[:sum(counts)] for r in rows[:points]], dtype=np.float64).reshape(points, -1)
        except ValueError:
            raise CloudFormatError("PCD ascii body has rows of a different length or non-numbers") from None
        positions = np.cumsum([0] + counts[:-1])
        return _xyzi({n: table[:, p] for n, p in zip(names, positions)}, points)
    if kind == "binary":
        if len(body) < points * point_size:
            raise CloudFormatError(f"PCD declares {points * point_size} bytes of points, body holds {len(body)}")
        record = np.dtype([(f"f{k}", dt, (c,)) for k, (dt, c) in enumerate(zip(dtypes, counts))])
        table = np.frombuffer(body, dtype=record, count=points)
        return _xyzi({n: table[f"f{k}"][:, 0] for k, n in enumerate(names)}, points)
    if kind == "binary_compressed":
        if len(body) < 8:
            raise CloudFormatError("binary_compressed PCD lacks its size words")
        compressed, uncompressed = int.from_bytes(body[:4], "little"), int.from_bytes(body[4:8], "little")
        if uncompressed != points * point_size:
            raise CloudFormatError(f"binary_compressed PCD: {uncompressed} bytes uncompressed, header implies "
                                   f"{points * point_size}")
        if max_bytes is not None and uncompressed > max_bytes:
            raise CloudTooLarge(f"binary_compressed PCD inflates to {uncompressed} bytes, over the limit of "
                                f"{max_bytes}")
        if len(body) - 8 < compressed:
            raise CloudFormatError(f"binary_compressed PCD declares {compressed} compressed bytes, body holds "
                                   f"{len(body) - 8}")
        raw = _lzf_decompress(body[8:8 + compressed], uncompressed)
        columns, position = {}, 0
        for name, dt, count in zip(names, dtypes, counts):  # field-major layout
            size = points * dt.itemsize * count
            columns[name] = np.frombuffer(raw, dtype=dt, count=points * count, offset=position)[::count]
            position += size
        return _xyzi(columns, points)
    raise CloudFormatError(f"PCD DATA {kind!r} is not ascii, binary or binary_compressed")


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def read_ply(data: bytes, max_points: int | None = None) -> np.ndarray:
    if not data.startswith(b"ply"):
        raise CloudFormatError("not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise CloudFormatError("PLY header has no end_header")
    body_start = data.find(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, vertices, properties, current, before = None, None, [], None, 0
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            current = words[1]
            if current == "vertex":
                try:
                    vertices = int(words[2])
                except ValueError:
                    raise CloudFormatError("PLY vertex count is not a number") from None
            elif vertices is None:
                before += 1
        elif words[0] == "property" and current == "vertex":
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise CloudFormatError(f"unsupported PLY vertex property {' '.join(words[1:])!r}")
            properties.append((words[2].lower(), words[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudFormatError(f"PLY format {fmt!r} is not ascii or binary")
    if vertices is None or vertices < 0:
        raise CloudFormatError("PLY has no vertex element")
    if before:
        raise CloudFormatError("PLY elements before 'vertex' are not supported")
    _check_points(vertices, max_points)
    names = [n for n, _ in properties]
    body = data[body_start:]
    if fmt == "ascii":
        rows = [r for r in body.decode("ascii", "replace").split("\n") if r.strip()][:vertices]
        if len(rows) < vertices:
            raise CloudFormatError(f"PLY declares {vertices} vertices but the body has {len(rows)} lines")
        try:
            table = np.array([r.split()[:len(names)] for r in rows], dtype=np.float64).reshape(vertices, len(names))
        except ValueError:
            raise CloudFormatError("PLY ascii body has rows of a different length or non-numbers") from None
        return _xyzi({n: table[:, k] for k, n in enumerate(names)}, vertices)
    order = "<" if fmt == "binary_little_endian" else ">"
    record = np.dtype([(n, order + _PLY_TYPES[t]) for n, t in properties])
    if len(body) < vertices * record.itemsize:
        raise CloudFormatError(f"PLY declares {vertices * record.itemsize} bytes of vertices, body holds {len(body)}")
    table = np.frombuffer(body, dtype=record, count=vertices)
    return _xyzi({n: table[n] for n in names}, vertices)


FORMATS = {".bin": "bin", ".npy": "npy", ".pcd": "pcd", ".ply": "ply"}


def decode_cloud(data: bytes, kind: str, point_dim: int = 4, max_points: int | None = None,
                 max_bytes: int | None = None) -> np.ndarray:
    """Bytes of format ``kind`` (bin, npy, pcd, ply) -> ``[N, 4]`` float32."""
    if kind == "bin":
        return read_bin(data, point_dim, max_points)
    if kind == "npy":
        return read_npy(data, max_points)
    if kind == "pcd":
        return read_pcd(data, max_points, max_bytes)
    if kind == "ply":
        return read_ply(data, max_points)
    raise CloudFormatError(f"unknown point-cloud format {kind!r}")


def read_cloud(path: str | Path, point_dim: int = 4) -> np.ndarray:
    """``[N, 4]`` float32 from a file, by its extension (.bin, .npy, .pcd, .ply)."""
    path = Path(path)
    kind = FORMATS.get(path.suffix.lower())
    if kind is None:
        raise CloudFormatError(f"{path}: unknown point-cloud format {path.suffix!r} (use .bin, .npy, .pcd or .ply)")
    return decode_cloud(path.read_bytes(), kind, point_dim)
