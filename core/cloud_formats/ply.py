"""Stanford ``.ply``: ascii and binary (little or big endian) bodies; the ``vertex`` element's x, y, z and
intensity. Every header line is checked before use; rows of an ascii body must hold every property."""

from __future__ import annotations

import numpy as np

from .columns import check_unique, xyzi
from .errors import CloudFormatError, DecodeLimits

__all__ = ["read_ply"]

TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
         "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
         "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
ENCODINGS = ("ascii", "binary_little_endian", "binary_big_endian")
MAX_PROPERTIES = 256


def _header(data: bytes) -> tuple[str, int, list[tuple[str, str]], bytes]:
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise CloudFormatError("not a PLY file (no 'ply' magic line)")
    end = data.find(b"end_header")
    if end < 0:
        raise CloudFormatError("PLY header has no end_header")
    newline = data.find(b"\n", end)
    body = data[newline + 1:] if newline >= 0 else b""
    encoding, vertices, properties, current, before = None, None, [], None, 0
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in ENCODINGS:
                raise CloudFormatError(f"PLY format {' '.join(words[1:2])!r} is not ascii or binary")
            encoding = words[1]
        elif words[0] == "element":
            if len(words) != 3:
                raise CloudFormatError(f"PLY element line {line.strip()[:80]!r} is not 'element NAME COUNT'")
            current = words[1]
            if current == "vertex":
                if vertices is not None:
                    raise CloudFormatError("PLY declares the vertex element twice")
                try:
                    vertices = int(words[2])
                except ValueError:
                    raise CloudFormatError(f"PLY vertex count {words[2][:40]!r} is not a number") from None
                if vertices < 0:
                    raise CloudFormatError(f"PLY vertex count {vertices} is negative")
            elif vertices is None:
                before += 1
        elif words[0] == "property" and current == "vertex":
            if len(words) != 3 or words[1] not in TYPES:
                raise CloudFormatError(f"unsupported PLY vertex property {' '.join(words[1:])[:80]!r}")
            properties.append((words[2].lower(), words[1]))
            if len(properties) > MAX_PROPERTIES:
                raise CloudFormatError(f"PLY vertex has more than {MAX_PROPERTIES} properties")
    if encoding is None:
        raise CloudFormatError("PLY header has no format line")
    if vertices is None:
        raise CloudFormatError("PLY has no vertex element")
    if before:
        raise CloudFormatError("PLY elements before 'vertex' are not supported")
    check_unique([n for n, _ in properties], "PLY vertex property")
    return encoding, vertices, properties, body


def read_ply(data: bytes, limits: DecodeLimits = DecodeLimits()) -> np.ndarray:
    """``[N, 4]`` float32 (x, y, z and intensity when present) from a PLY file's vertices."""
    encoding, vertices, properties, body = _header(data)
    names = [n for n, _ in properties]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CloudFormatError(f"the cloud has no {', '.join(missing)} field")
    limits.check_points(vertices)
    if encoding == "ascii":
        rows = [r for r in body.decode("ascii", "replace").split("\n") if r.strip()][:vertices]
        if len(rows) < vertices:
            raise CloudFormatError(f"PLY declares {vertices} vertices but the body has {len(rows)} lines")
        values = []
        for number, row in enumerate(rows, start=1):
            words = row.split()
            if len(words) < len(names):
                raise CloudFormatError(f"PLY ascii row {number} has {len(words)} values, the header declares "
                                       f"{len(names)}")
            values.append(words[:len(names)])
        try:
            table = np.array(values, dtype=np.float64).reshape(vertices, len(names))
        except ValueError:
            raise CloudFormatError("PLY ascii body holds a value that is not a number") from None
        return xyzi({n: table[:, k] for k, n in enumerate(names)}, vertices, limits.extra_columns)
    order = "<" if encoding == "binary_little_endian" else ">"
    record = np.dtype([(n, order + TYPES[t]) for n, t in properties])
    if len(body) < vertices * record.itemsize:
        raise CloudFormatError(f"PLY declares {vertices * record.itemsize} bytes of vertices, body holds {len(body)}")
    table = np.frombuffer(body, dtype=record, count=vertices)
    return xyzi({n: table[n] for n in names}, vertices, limits.extra_columns)
