"""Memory that follows the load: with onnxruntime's arena off, every request's buffers are malloc'ed and freed,
and glibc then decides whether freed memory goes back to the OS.

glibc serves large allocations with mmap (returned on free) only above a threshold that it raises, up to 32 MB,
each time such a block is freed. After a few requests every buffer of a detection is below the raised threshold,
comes from the heap, and stays resident when freed: the service's RSS grows with the largest mix of concurrent
clouds it has seen. Fixing the threshold keeps large buffers on mmap. ``make bench`` measures the resident
memory after rounds of mixed-size requests from 4 clients."""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["return_large_buffers_to_the_os"]

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def return_large_buffers_to_the_os(threshold_bytes: int = 1 << 20) -> bool:
    """Serve allocations of ``threshold_bytes`` and more by mmap for the rest of the process (glibc's
    ``mallopt(M_MMAP_THRESHOLD)``, which also stops the threshold from moving). Returns False where the C library
    is not glibc or refuses; nothing changes then."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes)))
    except (OSError, AttributeError):
        return False
