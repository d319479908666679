"""The machine's fp32 GEMM throughput, measured in the same run as the model (the GFLOP/s yardstick)."""

from __future__ import annotations

from tadp.core.timing import best_ms

__all__ = ["gemm_peak"]


def gemm_peak(threads: int, repeat: int = 10) -> float:
    """GFLOP/s of a 2048 x 2048 x 2048 float32 matmul in torch on ``threads`` threads: the best of ``repeat``
    runs after two warm-ups. A peak is what the machine can reach, so the fastest run counts, not the median: on
    a shared host a median caught in a slow spell put the yardstick below what the neck then achieved (one run
    here measured 65 GFLOP/s, and the neck ran at 103)."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return 2 * 2048 ** 3 / (best_ms(lambda: a @ b, repeat, warmup=2) / 1e3) / 1e9
