"""NumPy ``.npy``: one ``[N, >= 4]`` float32 or float64 array. The header is parsed by hand (never unpickled)
and every field is type-checked before use."""

from __future__ import annotations

import ast

import numpy as np

from .errors import MAX_POINT_DIM, CloudFormatError, CloudUnsupported, DecodeLimits

__all__ = ["read_npy"]

MAGIC = b"\x93NUMPY"
MAX_HEADER_BYTES = 65536  # numpy itself refuses headers over 10,000 bytes by default
DTYPES = {f"{order}{kind}": np.dtype(f"{order if order != '|' else '<'}{kind}")
          for order in "<>=|" for kind in ("f4", "f8")}


def _header(data: bytes) -> tuple[dict, int]:
    if data[:6] != MAGIC:
        if data[:2] == b"PK":
            raise CloudUnsupported("this is an .npz archive; send one .npy array")
        raise CloudFormatError("not an .npy file (bad magic)")
    if len(data) < 10:
        raise CloudFormatError("truncated .npy header")
    major = data[6]
    if major == 1:
        header_len, start = int.from_bytes(data[8:10], "little"), 10
    elif major in (2, 3):
        if len(data) < 12:
            raise CloudFormatError("truncated .npy header")
        header_len, start = int.from_bytes(data[8:12], "little"), 12
    else:
        raise CloudFormatError(f"unsupported .npy version {major}")
    if header_len > MAX_HEADER_BYTES:
        raise CloudFormatError(f".npy header of {header_len} bytes is over the {MAX_HEADER_BYTES}-byte limit")
    if len(data) < start + header_len:
        raise CloudFormatError("truncated .npy header")
    text = data[start:start + header_len].decode("latin1")
    try:
        header = ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        raise CloudFormatError("malformed .npy header: not a Python literal") from None
    if not isinstance(header, dict):
        raise CloudFormatError(f"malformed .npy header: a {type(header).__name__}, not a dict")
    missing = [k for k in ("descr", "fortran_order", "shape") if k not in header]
    if missing:
        raise CloudFormatError(f"malformed .npy header: no {', '.join(missing)}")
    return header, start + header_len


def _shape(value) -> tuple[int, int]:
    if not isinstance(value, tuple):
        raise CloudFormatError(f".npy header field 'shape' must be a tuple, got {type(value).__name__}")
    if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in value):
        raise CloudFormatError(f".npy header field 'shape' must hold non-negative integers, got {value!r}")
    if len(value) != 2 or not 4 <= value[1] <= MAX_POINT_DIM:
        raise CloudFormatError(f".npy shape {value} is not [N, C] with 4 <= C <= {MAX_POINT_DIM}")
    return value


def read_npy(data: bytes, limits: DecodeLimits = DecodeLimits()) -> np.ndarray:
    """``[N, 4]`` float32 from a ``.npy`` array ``[N, C]``, ``4 <= C <= 64``; columns past the fourth dropped."""
    header, offset = _header(data)
    descr, fortran = header["descr"], header["fortran_order"]
    if not isinstance(descr, str):
        raise CloudFormatError("structured .npy arrays are not supported; send a plain [N, 4] float array")
    dtype = DTYPES.get(descr)
    if dtype is None:
        raise CloudFormatError(f".npy dtype {descr!r} is not float32 or float64 (object arrays are refused)")
    if not isinstance(fortran, bool):
        raise CloudFormatError(f".npy header field 'fortran_order' must be True or False, got {fortran!r}")
    rows, cols = _shape(header["shape"])
    limits.check_points(rows)
    expected = rows * cols * dtype.itemsize
    if len(data) - offset < expected:
        raise CloudFormatError(f".npy header declares {expected} bytes of data but the body holds "
                               f"{len(data) - offset}")
    if cols < limits.columns:
        raise CloudFormatError(f".npy has {cols} columns; the model reads {limits.columns} (x, y, z, intensity, "
                               f"{', '.join(limits.extra_columns)})")
    array = np.frombuffer(data, dtype=dtype, count=rows * cols, offset=offset)
    array = array.reshape(cols, rows).T if fortran else array.reshape(rows, cols)
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(array[:, :limits.columns], dtype=np.float32)
