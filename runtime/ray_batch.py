"""The fan-out of :func:`tadp.runtime.batch.detect_batch` on Ray Data (``tadp detect-batch --ray``).

The clouds' paths are a Ray dataset; ``map_batches`` runs them through a pool of ``workers`` actors, each
holding one session of ``options.threads`` threads and reserving as many Ray CPUs, and writing its clouds'
outputs itself, as the local pool's workers do. Only paths and one status row per cloud travel, so on an
existing cluster the input and output folders must be on a filesystem every node sees.

This module imports Ray: it is loaded only when Ray is asked for (the optional ``ray`` extra)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from . import batch

__all__ = ["RayDataRunner", "run_on_ray"]


class _CloudWorker:
    """One Ray Data actor: a :class:`~tadp.runtime.batch.BatchWorker` opened once, then a batch of paths in, their
    status rows out."""

    def __init__(self, out_dir: str, options: batch.BatchOptions):
        self.worker = batch.BatchWorker(options)
        self.out_dir = out_dir

    def __call__(self, rows: dict) -> dict:
        statuses = [self.worker.detect_one(str(path), self.out_dir) for path in rows["file"]]
        # One JSON string per cloud: the status's keys differ between success and failure.
        return {"status": np.array([json.dumps(s) for s in statuses], dtype=object)}


def run_on_ray(todo: list[Path], out_dir: Path, options: batch.BatchOptions, workers: int,
               on_status: Callable[[dict], None], address: str | None = None) -> None:
    """Detect ``todo`` on ``workers`` Ray actors, calling ``on_status`` as each cloud finishes.

    ``address``: an existing cluster (``auto``, ``HOST:6379``, ``ray://HOST:10001``); None starts a local one for
    this call (stopped after it). A Ray session already open in this process is used as it is."""
    import logging

    import ray

    opened_here = not ray.is_initialized()
    if opened_here:
        ray.init(address=address or "local", include_dashboard=False, log_to_driver=False,
                 logging_level="WARNING")
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if workers * options.threads > cpus:  # the actors would wait for CPUs forever
            raise ValueError(f"{workers} worker(s) x {options.threads} thread(s) reserve {workers * options.threads}"
                             f" CPUs; the Ray cluster has {cpus:g}")
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False  # the caller's bar counts clouds; Ray's would count blocks
        context.print_on_execution_start = False
        logging.getLogger("ray.data").setLevel(logging.WARNING)
        paths = ray.data.from_items([{"file": str(p)} for p in todo], override_num_blocks=min(len(todo), 200))
        results = paths.map_batches(_CloudWorker, fn_constructor_kwargs={"out_dir": str(out_dir),
                                                                         "options": options},
                                    batch_size=1, compute=ray.data.ActorPoolStrategy(size=workers),
                                    num_cpus=options.threads)
        for row in results.iter_rows():
            on_status(json.loads(row["status"]))
    finally:
        if opened_here:
            ray.shutdown()


class RayDataRunner:
    """:func:`tadp.runtime.batch.detect_batch`'s runner on Ray Data: ``workers`` actors on the cluster at
    ``address`` (None: a local one for the call)."""

    engine = "ray"

    def __init__(self, workers: int = 1, address: str | None = None):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.address = workers, address

    def run(self, todo: list[Path], out_dir: Path, options: batch.BatchOptions,
            on_status: Callable[[dict], None]) -> None:
        run_on_ray(todo, out_dir, options, self.workers, on_status, address=self.address)
