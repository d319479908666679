"""Wall-clock timing for the benchmarks: :mod:`tadp.core.timing`, where ``tadp info`` reads it too."""

from tadp.core.timing import best_ms, median_ms, stage_median_ms, wall_times_ms

__all__ = ["median_ms", "best_ms", "wall_times_ms", "stage_median_ms"]
