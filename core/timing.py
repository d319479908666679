"""Wall-clock timing shared by every benchmark and by ``tadp info``'s stage times."""

from __future__ import annotations

import statistics
import time

__all__ = ["median_ms", "best_ms", "wall_times_ms", "stage_median_ms"]

# A stage this much faster than the budget gets more runs than asked for, up to STAGE_MOST_RUNS.
STAGE_BUDGET_MS = 500.0
STAGE_MOST_RUNS = 21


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


def stage_median_ms(fn, repeat: int, budget_ms: float = STAGE_BUDGET_MS, most: int = STAGE_MOST_RUNS) -> float:
    """Median wall time of ``fn()`` in ms over at least ``repeat`` runs after one untimed one; a fast stage gets as
    many runs as fit in ``budget_ms`` (by its first timed run), up to ``most``.

    On a shared machine a median of three 5-20 ms runs moves with every slow spell, while the stages it is
    compared with take seconds; the extra runs cost at most ``budget_ms`` per stage."""
    fn()
    first = wall_times_ms(fn, 1, warmup=0)[0]
    runs = max(repeat, min(most, int(budget_ms / max(first, 1e-3))))
    return statistics.median([first, *wall_times_ms(fn, runs - 1, warmup=0)])
