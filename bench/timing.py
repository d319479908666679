"""Wall-clock timing shared by every benchmark."""

from __future__ import annotations

import statistics
import time

__all__ = ["median_ms", "best_ms", "wall_times_ms"]


def wall_times_ms(fn, repeat: int, warmup: int = 1) -> list[float]:
    """Wall time of each of ``repeat`` runs of ``fn()`` in ms, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return times


def median_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in ms over ``repeat`` runs after ``warmup`` untimed ones."""
    return statistics.median(wall_times_ms(fn, repeat, warmup))


def best_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Fastest wall time of ``fn()`` in ms over ``repeat`` runs after ``warmup`` untimed ones."""
    return min(wall_times_ms(fn, repeat, warmup))
