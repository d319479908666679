"""Valid files of every registered cloud format, built from one small cloud (for decoder tests and fuzzing)."""

from __future__ import annotations

import io
import struct

import numpy as np

CLOUD = np.array([[1.5, -2.0, 0.25, 0.5], [10.0, 3.0, -1.0, 0.0], [0.0, 0.0, 0.0, 0.99]], dtype=np.float32)


def lzf_literals(raw: bytes) -> bytes:
    """An LZF stream of literal runs only (valid input for any LZF decoder)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_header(fields="x y z intensity", size="4 4 4 4", type_="F F F F", count="1 1 1 1", width=None,
               points=None, data="binary", n=0) -> bytes:
    width = n if width is None else width
    points = n if points is None else points
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
            f"WIDTH {width}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n").encode()


def ply_header(n: int, encoding: str = "binary_little_endian",
               properties=("float x", "float y", "float z", "float intensity")) -> bytes:
    lines = ["ply", f"format {encoding} 1.0", f"element vertex {n}", *(f"property {p}" for p in properties),
             "end_header"]
    return ("\n".join(lines) + "\n").encode()


def ascii_rows(cloud: np.ndarray) -> bytes:
    return ("\n".join(" ".join(f"{v:.9g}" for v in row) for row in cloud) + "\n").encode()


def valid_files(cloud: np.ndarray = CLOUD) -> dict[str, list[bytes]]:
    """Format name -> valid encodings of ``cloud`` (every variant each decoder supports)."""
    n = len(cloud)
    npy = []
    for dtype, fortran in (("<f4", False), ("<f8", False), (">f8", True)):
        buffer = io.BytesIO()
        np.save(buffer, np.asfortranarray(cloud.astype(dtype)) if fortran else cloud.astype(dtype))
        npy.append(buffer.getvalue())
    field_major = cloud.T.astype("<f4").tobytes()
    compressed = lzf_literals(field_major)
    return {
        "bin": [cloud.astype("<f4").tobytes()],
        "npy": npy,
        "pcd": [pcd_header(n=n) + cloud.astype("<f4").tobytes(),
                pcd_header(n=n, data="ascii") + ascii_rows(cloud),
                pcd_header(n=n, data="binary_compressed") + struct.pack("<II", len(compressed), len(field_major))
                + compressed],
        "ply": [ply_header(n) + cloud.astype("<f4").tobytes(),
                ply_header(n, "binary_big_endian") + cloud.astype(">f4").tobytes(),
                ply_header(n, "ascii") + ascii_rows(cloud)],
    }
