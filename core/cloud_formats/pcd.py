"""Point Cloud Library ``.pcd`` (v0.7): ascii, binary and binary_compressed (LZF, field-major) bodies.

Every header field is checked for presence, type and range before use; rows of an ascii body must hold every
declared value."""

from __future__ import annotations

import numpy as np

from .columns import check_unique, xyzi
from .errors import CloudFormatError, CloudTooLarge, DecodeLimits

__all__ = ["read_pcd", "lzf_decompress"]

TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
         ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
MAX_FIELDS = 256
MAX_COUNT = 4096  # values of one field per point (PCL's largest descriptor, VFH, has 308)
MAX_HEADER_LINES = 32


def lzf_decompress(data: bytes, expected: int) -> bytes:
    """LZF (liblzf) decompression, refusing to produce more or fewer than ``expected`` bytes."""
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


def _header(data: bytes) -> tuple[dict[str, list[str]], int]:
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
        key = key.upper()
        if key in header:
            raise CloudFormatError(f"PCD header repeats {key}")
        header[key] = values
        if key == "DATA":
            return header, offset
        if len(header) >= MAX_HEADER_LINES:
            raise CloudFormatError("PCD header too long")


def _integers(header: dict, key: str, default: list[str] | None = None) -> list[int]:
    values = header.get(key, default)
    if values is None:
        raise CloudFormatError(f"PCD header lacks {key}")
    try:
        numbers = [int(v) for v in values]
    except ValueError:
        raise CloudFormatError(f"PCD {key} must hold integers, got {' '.join(values)[:80]!r}") from None
    if any(v < 0 for v in numbers):
        raise CloudFormatError(f"PCD {key} must not be negative, got {' '.join(values)[:80]!r}")
    return numbers


def _single(header: dict, key: str, default: str | None = None) -> int:
    values = _integers(header, key, None if default is None else [default])
    if len(values) != 1:
        raise CloudFormatError(f"PCD {key} must be one integer, got {len(values)} values")
    return values[0]


def read_pcd(data: bytes, limits: DecodeLimits = DecodeLimits()) -> np.ndarray:
    """``[N, 4]`` float32 (x, y, z and intensity when present) from a PCD file."""
    header, offset = _header(data)
    if "FIELDS" not in header or "TYPE" not in header:
        raise CloudFormatError("PCD header lacks FIELDS or TYPE")
    fields, types = header["FIELDS"], [t.upper() for t in header["TYPE"]]
    sizes = _integers(header, "SIZE")
    counts = _integers(header, "COUNT", ["1"] * len(fields))
    width, height = _single(header, "WIDTH"), _single(header, "HEIGHT", "1")
    points = _single(header, "POINTS", str(width * height))
    if not header["DATA"]:
        raise CloudFormatError("PCD DATA names no encoding")
    kind = header["DATA"][0].lower()
    if not 1 <= len(fields) <= MAX_FIELDS:
        raise CloudFormatError(f"PCD must declare 1 to {MAX_FIELDS} FIELDS, got {len(fields)}")
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise CloudFormatError(f"PCD FIELDS ({len(fields)}), SIZE ({len(sizes)}), TYPE ({len(types)}) and COUNT "
                               f"({len(counts)}) differ in length")
    if points != width * height:
        raise CloudFormatError(f"PCD POINTS {points} != WIDTH x HEIGHT ({width} x {height})")
    for name, t, s, c in zip(fields, types, sizes, counts):
        if (t, s) not in TYPES:
            raise CloudFormatError(f"PCD field {name!r}: TYPE {t} with SIZE {s} is not supported")
        if not 1 <= c <= MAX_COUNT:
            raise CloudFormatError(f"PCD field {name!r}: COUNT {c} is outside 1..{MAX_COUNT}")
    names = [f.lower() for f in fields]
    check_unique(names, "PCD field", ignore=("_",))  # "_" pads records in PCL's own files
    limits.check_points(points)
    dtypes = [np.dtype("<" + TYPES[(t, s)]) for t, s in zip(types, sizes)]
    point_size = sum(s * c for s, c in zip(sizes, counts))
    body = data[offset:]
    if kind == "ascii":
        return _ascii(body, names, counts, points, limits.extra_columns)
    if kind == "binary":
        if len(body) < points * point_size:
            raise CloudFormatError(f"PCD declares {points * point_size} bytes of points, body holds {len(body)}")
        record = np.dtype([(f"f{k}", dt, (c,)) for k, (dt, c) in enumerate(zip(dtypes, counts))])
        table = np.frombuffer(body, dtype=record, count=points)
        return xyzi({n: table[f"f{k}"][:, 0] for k, n in enumerate(names)}, points, limits.extra_columns)
    if kind == "binary_compressed":
        return _compressed(body, names, dtypes, counts, points, point_size, limits)
    raise CloudFormatError(f"PCD DATA {kind!r} is not ascii, binary or binary_compressed")


def _ascii(body: bytes, names: list[str], counts: list[int], points: int, extra: tuple[str, ...] = ()) -> np.ndarray:
    rows = [r for r in body.decode("ascii", "replace").split("\n") if r.strip()]
    if len(rows) < points:
        raise CloudFormatError(f"PCD declares {points} points but the body has {len(rows)} lines")
    width = sum(counts)
    values = []
    for number, row in enumerate(rows[:points], start=1):
        words = row.split()
        if len(words) < width:
            raise CloudFormatError(f"PCD ascii row {number} has {len(words)} values, the header declares {width}")
        values.append(words[:width])
    try:
        table = np.array(values, dtype=np.float64).reshape(points, width)
    except ValueError:
        raise CloudFormatError("PCD ascii body holds a value that is not a number") from None
    positions = np.cumsum([0] + counts[:-1])
    return xyzi({n: table[:, p] for n, p in zip(names, positions)}, points, extra)


def _compressed(body: bytes, names, dtypes, counts, points: int, point_size: int,
                limits: DecodeLimits) -> np.ndarray:
    if len(body) < 8:
        raise CloudFormatError("binary_compressed PCD lacks its size words")
    compressed, uncompressed = int.from_bytes(body[:4], "little"), int.from_bytes(body[4:8], "little")
    if uncompressed != points * point_size:
        raise CloudFormatError(f"binary_compressed PCD: {uncompressed} bytes uncompressed, header implies "
                               f"{points * point_size}")
    try:
        limits.check_bytes(uncompressed, "binary_compressed PCD, inflated,")
    except CloudTooLarge:
        raise CloudTooLarge(f"binary_compressed PCD inflates to {uncompressed} bytes, over the limit of "
                            f"{limits.max_bytes}") from None
    if len(body) - 8 < compressed:
        raise CloudFormatError(f"binary_compressed PCD declares {compressed} compressed bytes, body holds "
                               f"{len(body) - 8}")
    raw = lzf_decompress(body[8:8 + compressed], uncompressed)
    columns, position = {}, 0
    for name, dt, count in zip(names, dtypes, counts):  # field-major layout
        columns[name] = np.frombuffer(raw, dtype=dt, count=points * count, offset=position)[::count]
        position += points * dt.itemsize * count
    return xyzi(columns, points, limits.extra_columns)
