"""Detection over a folder of point clouds: one JSON (and KITTI label file) per cloud, resumable, failures
recorded, fanned out over a local process pool or, when asked, Ray Data (:mod:`tadp.runtime.ray_batch`).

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
from typing import Any, Callable

from tadp.core.cloud_formats import read_cloud, suffixes

__all__ = ["BatchOptions", "BatchSummary", "cloud_files", "detect_batch", "ENGINES"]

ENGINES = ("local", "ray")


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


def _write_atomically(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)


_DETECTOR = None  # one per worker process, opened by _open_model


def _open_model(options: BatchOptions) -> None:
    global _DETECTOR
    from tadp.runtime.detector import Detector

    _DETECTOR = Detector(options.model_path, threads=options.threads, runtime=options.runtime,
                         precision=options.precision)


def _detect_one(path: str, out_dir: str, options: BatchOptions) -> dict:
    """Detect one cloud and write its outputs; never raises for a bad cloud (the status says why)."""
    start = time.perf_counter()
    source, out = Path(path), Path(out_dir)
    try:
        extra = tuple(_DETECTOR.backend.point_columns[4:])
        points = read_cloud(source, point_dim=options.point_dim, extra_columns=extra)
        result = _DETECTOR.detect(points, options.score_threshold, options.nms_iou, options.max_detections)
        if options.calib_dir is not None:
            from tadp.core.kitti import Calibration

            calib = Path(options.calib_dir) / f"{source.stem}.txt"
            if not calib.is_file():
                raise FileNotFoundError(f"no calibration file {calib} for KITTI labels")
            _write_atomically(out / "label_2" / f"{source.stem}.txt",
                              result.kitti_labels(Calibration.from_file(calib)))
        record = {"file": str(source), "model": str(options.model_path), "num_points": result.num_points,
                  "num_points_dropped": result.num_points_dropped, "boxes": [b.as_dict() for b in result.boxes]}
        _write_atomically(out / "json" / f"{source.stem}.json", json.dumps(record, indent=1))
        return {"file": str(source), "ok": True, "boxes": len(result.array),
                "seconds": time.perf_counter() - start}
    except Exception as error:  # a bad cloud is recorded and the batch goes on
        return {"file": str(source), "ok": False, "error": type(error).__name__, "message": str(error),
                "seconds": time.perf_counter() - start}


def _run_in_pool(todo: list[Path], out_dir: Path, options: BatchOptions, workers: int,
                 on_status: Callable[[dict], None]) -> None:
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_open_model,
                             initargs=(options,)) as pool:
        futures = {pool.submit(_detect_one, str(p), str(out_dir), options): p for p in todo}
        for future in as_completed(futures):
            try:
                on_status(future.result())
            except BrokenProcessPool as error:  # a worker died (killed, out of memory): the cloud is recorded
                on_status({"file": str(futures[future]), "ok": False, "error": "WorkerDied",
                           "message": f"the worker process detecting it died: {error}"})


def detect_batch(input_dir: str | Path, out_dir: str | Path, options: BatchOptions, workers: int = 1,
                 overwrite: bool = False, progress: Callable[..., Any] | None = None, engine: str = "local",
                 ray_address: str | None = None) -> BatchSummary:
    """Detect every cloud of ``input_dir`` (see :func:`cloud_files`) into ``out_dir``.

    ``workers``: processes, each with ``options.threads`` threads (1 with the local engine: in this process).
    ``engine``: ``local`` (a process pool on this machine) or ``ray`` (Ray Data actors,
    :mod:`tadp.runtime.ray_batch`; on the cluster at ``ray_address``, else a local one). ``overwrite``: detect
    clouds already done again. ``progress``: called with ``total=`` the clouds to detect, returns a bar with
    ``update(n)`` and ``close()`` (``tqdm``, or a partial of it)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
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
        if engine == "ray":
            from .ray_batch import run_on_ray

            run_on_ray(todo, out, options, workers, on_status, address=ray_address)
        elif workers == 1:
            _open_model(options)
            for path in todo:
                on_status(_detect_one(str(path), str(out), options))
        else:
            _run_in_pool(todo, out, options, workers, on_status)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    errors.sort(key=lambda e: e["file"])
    _write_atomically(out / "errors.jsonl", "".join(json.dumps(e) + "\n" for e in errors))
    summary = BatchSummary(files=len(files), done=counts["done"], skipped=len(done_before), failed=len(errors),
                           engine=engine, workers=workers, threads_per_worker=options.threads,
                           seconds=round(seconds, 3),
                           frames_per_second=round(counts["done"] / seconds, 3) if counts["done"] else 0.0,
                           errors=errors)
    _write_atomically(out / "summary.json", json.dumps(summary.as_dict(), indent=1))
    return summary
