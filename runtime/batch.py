"""Detection over a folder of point clouds: one JSON (and KITTI label file) per cloud, resumable, failures
recorded, fanned out by a runner: a local process pool (:class:`LocalRunner`) or Ray Data
(:class:`tadp.runtime.ray_batch.RayDataRunner`).

The output folder is the job's state. A cloud is done when ``json/<stem>.json`` exists: it is written last and
atomically (temp file, then rename), after the label file, so an interrupted job leaves no half-written result
and a rerun skips exactly the finished clouds. A cloud that cannot be read or detected is recorded in
``errors.jsonl`` (file, error type, message) while the others go on; a rerun tries it again. ``summary.json``
holds the counts and the throughput of the last run.

Each worker process opens the ONNX file once (its own session, ``threads`` intra-op threads) and writes its
clouds' outputs itself, so only file names and one status line per cloud cross process boundaries."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Protocol

from tadp.core.cloud_formats import read_cloud, suffixes
from tadp.core.pipeline import BOX_SCHEMA

__all__ = ["BatchOptions", "BatchSummary", "BatchWorker", "LocalRunner", "Runner", "cloud_files", "detect_batch",
           "write_atomically"]


@dataclass(frozen=True)
class BatchOptions:
    """What every worker needs to open the model and write one cloud's outputs.

    ``calib_dir``: KITTI calibration files named as the clouds (``<stem>.txt``); with it, each cloud also gets
    ``label_2/<stem>.txt`` in the camera frame, and a cloud without its calibration file fails. ``point_dim``:
    float32 values per point of ``.bin`` files."""

    model_path: str
    threads: int = 1
    runtime: str = "onnxruntime"
    precision: str = "f32"
    point_dim: int = 4
    calib_dir: str | None = None
    score_threshold: float | None = None
    nms_iou: float | None = None
    max_detections: int | None = None


@dataclass
class BatchSummary:
    """Counts of one run: ``done`` detected now, ``skipped`` already done before, ``failed`` recorded in
    ``errors.jsonl``; ``engine``: ``local`` or ``ray``; ``frames_per_second`` over the clouds detected in this
    run's wall time."""

    files: int
    done: int
    skipped: int
    failed: int
    engine: str
    workers: int
    threads_per_worker: int
    seconds: float
    frames_per_second: float
    errors: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def cloud_files(input_dir: str | Path) -> list[Path]:
    """The clouds directly in ``input_dir`` whose suffix a reader is registered for, sorted by name."""
    known = set(suffixes())
    folder = Path(input_dir)
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder} is not a folder")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in known)


def write_atomically(path: Path, text: str) -> None:
    """``text`` into ``path`` through a temporary file and a rename: a reader never sees half a file."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)


class BatchWorker:
    """One worker's model, opened once, and the detection of one cloud into the output folder. Both pools run
    clouds through it: :class:`LocalRunner`'s processes and :class:`tadp.runtime.ray_batch.RayDataRunner`'s
    actors."""

    def __init__(self, options: BatchOptions):
        from tadp.runtime.detector import Detector

        self.options = options
        self.detector = Detector(options.model_path, threads=options.threads, runtime=options.runtime,
                                 precision=options.precision)

    def detect_one(self, path: str, out_dir: str) -> dict:
        """Detect one cloud and write its outputs; never raises for a bad cloud (the status says why)."""
        options = self.options
        start = time.perf_counter()
        source, out = Path(path), Path(out_dir)
        try:
            extra = tuple(self.detector.backend.point_columns[4:])
            points = read_cloud(source, point_dim=options.point_dim, extra_columns=extra)
            result = self.detector.detect(points, options.score_threshold, options.nms_iou, options.max_detections)
            if options.calib_dir is not None:
                from tadp.core.kitti import Calibration

                calib = Path(options.calib_dir) / f"{source.stem}.txt"
                if not calib.is_file():
                    raise FileNotFoundError(f"no calibration file {calib} for KITTI labels")
                write_atomically(out / "label_2" / f"{source.stem}.txt",
                                  result.kitti_labels(Calibration.from_file(calib)))
            record = {"box_schema": BOX_SCHEMA, "file": str(source), "model": str(options.model_path),
                      "num_points": result.num_points,
                      "num_points_dropped": result.num_points_dropped, "boxes": [b.as_dict() for b in result.boxes]}
            write_atomically(out / "json" / f"{source.stem}.json", json.dumps(record, indent=1))
            return {"file": str(source), "ok": True, "boxes": len(result.array),
                    "seconds": time.perf_counter() - start}
        except Exception as error:  # a bad cloud is recorded and the batch goes on
            return {"file": str(source), "ok": False, "error": type(error).__name__, "message": str(error),
                    "seconds": time.perf_counter() - start}


_WORKER: BatchWorker | None = None  # one per pool process, opened by its initializer


def _open_pool_worker(options: BatchOptions) -> None:
    global _WORKER
    _WORKER = BatchWorker(options)


def _pool_detect_one(path: str, out_dir: str) -> dict:
    return _WORKER.detect_one(path, out_dir)


class LocalRunner:
    """Clouds on this machine: in this process (``workers == 1``) or a pool of ``workers`` spawned processes,
    each with its own :class:`BatchWorker`."""

    engine = "local"

    def __init__(self, workers: int = 1):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers

    def run(self, todo: list[Path], out_dir: Path, options: BatchOptions, on_status: Callable[[dict], None]) -> None:
        if self.workers == 1:
            worker = BatchWorker(options)
            for path in todo:
                on_status(worker.detect_one(str(path), str(out_dir)))
            return
        with ProcessPoolExecutor(self.workers, mp_context=get_context("spawn"), initializer=_open_pool_worker,
                                 initargs=(options,)) as pool:
            futures = {pool.submit(_pool_detect_one, str(p), str(out_dir)): p for p in todo}
            for future in as_completed(futures):
                try:
                    on_status(future.result())
                except BrokenProcessPool as error:  # a worker died (killed, out of memory): the cloud is recorded
                    on_status({"file": str(futures[future]), "ok": False, "error": "WorkerDied",
                               "message": f"the worker process detecting it died: {error}"})


class Runner(Protocol):
    """How the clouds are fanned out: :class:`LocalRunner`, or :class:`tadp.runtime.ray_batch.RayDataRunner`."""

    engine: str
    workers: int

    def run(self, todo: list[Path], out_dir: Path, options: BatchOptions,
            on_status: Callable[[dict], None]) -> None: ...


def detect_batch(input_dir: str | Path, out_dir: str | Path, options: BatchOptions, runner: Runner | None = None,
                 overwrite: bool = False, progress: Callable[..., Any] | None = None) -> BatchSummary:
    """Detect every cloud of ``input_dir`` (see :func:`cloud_files`) into ``out_dir``.

    ``runner``: how the clouds are fanned out (default: :class:`LocalRunner` with one worker, in this process;
    :class:`tadp.runtime.ray_batch.RayDataRunner` for Ray Data actors). ``overwrite``: detect clouds already done
    again. ``progress``: called with ``total=`` the clouds to detect, returns a bar with ``update(n)`` and
    ``close()`` (``tqdm``, or a partial of it)."""
    runner = runner or LocalRunner()
    files = cloud_files(input_dir)
    out = Path(out_dir)
    for sub in ("json", "label_2") if options.calib_dir is not None else ("json",):
        (out / sub).mkdir(parents=True, exist_ok=True)
    if options.calib_dir is not None and not Path(options.calib_dir).is_dir():
        raise NotADirectoryError(f"calibration folder {options.calib_dir} is not a folder")
    done_before = {p for p in files if (out / "json" / f"{p.stem}.json").is_file()} if not overwrite else set()
    todo = [p for p in files if p not in done_before]
    errors: list[dict] = []
    counts = {"done": 0}
    bar = progress(total=len(todo)) if progress is not None else None

    def on_status(status: dict) -> None:
        if status["ok"]:
            counts["done"] += 1
        else:
            errors.append({k: status[k] for k in ("file", "error", "message")})
        if bar is not None:
            bar.update(1)

    start = time.perf_counter()
    if todo:
        runner.run(todo, out, options, on_status)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    errors.sort(key=lambda e: e["file"])
    write_atomically(out / "errors.jsonl", "".join(json.dumps(e) + "\n" for e in errors))
    summary = BatchSummary(files=len(files), done=counts["done"], skipped=len(done_before), failed=len(errors),
                           engine=runner.engine, workers=runner.workers, threads_per_worker=options.threads,
                           seconds=round(seconds, 3),
                           frames_per_second=round(counts["done"] / seconds, 3) if counts["done"] else 0.0,
                           errors=errors)
    write_atomically(out / "summary.json", json.dumps(summary.as_dict(), indent=1))
    return summary
