"""The machine's fp32 GEMM throughput, measured in the same run as the model (the GFLOP/s yardstick)."""

from __future__ import annotations

from .timing import median_ms

__all__ = ["gemm_peak"]


def gemm_peak(threads: int) -> float:
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    ms = median_ms(lambda: a @ b, 5, warmup=2)
    return 2 * 2048 ** 3 / (ms / 1e3) / 1e9
