"""Detection over a ROS recording: every PointCloud2 of one topic, resumable, bad messages recorded, the
detections written back as a recording (:mod:`tadp.runtime.bags`).

The output folder is the job's state, as for a folder of clouds (:mod:`tadp.runtime.batch`): a message is done
when ``json/<index>.json`` exists (written last and atomically; ``index`` is its position on the topic, six
digits); one that cannot be decoded or detected goes to ``errors.jsonl`` with its index and log time, and the
run goes on; a rerun detects only what is not done. The output recording (``detections/`` for a ROS 2 bag,
``detections.bag`` for ROS 1) is rebuilt at the end of every run from all the JSON files, so it always holds
every message done so far, on the input's log times, stamps and ``frame_id``.

Messages are decoded and detected in order in this process, with ``options.threads`` intra-op threads."""

from __future__ import annotations

import itertools
import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tadp.core.cloud_formats.pointcloud2 import PointCloud2Layout, decode_pointcloud2
from tadp.core.pipeline import BOX_SCHEMA

from .bags import BagError, BagWriter, bag_kind, is_bag, read_cloud_messages
from .batch import BatchOptions, BatchSummary, write_atomically

__all__ = ["detect_bag", "output_bag_path"]

FrameCallback = Callable[[int, int, np.ndarray, list[dict]], None]


def output_bag_path(out_dir: str | Path, kind: str) -> Path:
    return Path(out_dir) / ("detections.bag" if kind == "ros1" else "detections")


def detect_bag(bag: str | Path, out_dir: str | Path, options: BatchOptions, topic: str,
               intensity_scale: float | str = "auto", overwrite: bool = False,
               progress: Callable[..., Any] | None = None, on_frame: FrameCallback | None = None) -> BatchSummary:
    """Detect every PointCloud2 on ``topic`` of ``bag`` into ``out_dir``.

    ``intensity_scale``: ``"auto"`` or a multiplier (see :mod:`tadp.core.cloud_formats.pointcloud2`).
    ``on_frame(index, log_time_ns, points, boxes)``: called for each message decoded, done now or before (a
    Rerun recording is written from it). ``progress``: as :func:`tadp.runtime.batch.detect_batch`'s.

    Raises:
        tadp.runtime.bags.BagError: not a bag, no such topic, or not a PointCloud2 topic (nothing is written)."""
    from tadp.core.cloud_formats import DecodeLimits
    from tadp.runtime.detector import Detector

    if not is_bag(bag):
        raise BagError(f"{bag} is neither a ROS 1 .bag file nor a ROS 2 bag folder (with metadata.yaml)")
    kind, storage = bag_kind(bag)
    out = Path(out_dir)
    messages = read_cloud_messages(bag, topic)
    first = next(messages, None)  # a missing topic fails here, before anything is written
    (out / "json").mkdir(parents=True, exist_ok=True)
    detector = Detector(options.model_path, threads=options.threads, runtime=options.runtime,
                        precision=options.precision)
    limits = DecodeLimits(extra_columns=tuple(detector.backend.point_columns[4:]))
    errors: list[dict] = []
    counts = {"messages": 0, "done": 0, "skipped": 0}
    bar = progress() if progress is not None else None
    start = time.perf_counter()
    for item in itertools.chain([first] if first is not None else [], messages):
        counts["messages"] += 1
        record_path = out / "json" / f"{item.index:06d}.json"
        try:
            if item.error is not None:
                raise ValueError(f"cannot deserialise the message: {item.error}")
            points, info = decode_pointcloud2(PointCloud2Layout.of_message(item.message), item.message.data,
                                              intensity_scale, limits)
            if record_path.is_file() and not overwrite:
                boxes = json.loads(record_path.read_text())["boxes"]
                counts["skipped"] += 1
            else:
                result = detector.detect(points, options.score_threshold, options.nms_iou, options.max_detections)
                boxes = [b.as_dict() for b in result.boxes]
                record = {"box_schema": BOX_SCHEMA, "bag": str(bag), "topic": topic, "message_index": item.index,
                          "log_time_ns": item.log_time_ns, "stamp_ns": item.stamp_ns, "frame_id": item.frame_id,
                          "model": str(options.model_path), "num_points": result.num_points,
                          "num_points_dropped": result.num_points_dropped + info["invalid_points"],
                          "intensity_field": info["intensity_field"],
                          "intensity_multiplier": info["intensity_multiplier"], "boxes": boxes}
                write_atomically(record_path, json.dumps(record, indent=1))
                counts["done"] += 1
            if on_frame is not None:
                on_frame(item.index, item.log_time_ns, points, boxes)
        except Exception as error:  # a bad message is recorded and the run goes on
            errors.append({"message_index": item.index, "log_time_ns": item.log_time_ns,
                           "error": type(error).__name__, "message": str(error)})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    write_atomically(out / "errors.jsonl", "".join(json.dumps(e) + "\n" for e in errors))
    written = write_output_bag(out, kind, storage)
    summary = BatchSummary(files=counts["messages"], done=counts["done"], skipped=counts["skipped"],
                           failed=len(errors), engine="local", workers=1, threads_per_worker=options.threads,
                           seconds=round(seconds, 3),
                           frames_per_second=round(counts["done"] / seconds, 3) if counts["done"] else 0.0,
                           errors=errors)
    report = summary.as_dict() | {"bag": str(bag), "topic": topic, "output_bag": str(output_bag_path(out, kind)),
                                  "output_messages": written}
    write_atomically(out / "summary.json", json.dumps(report, indent=1))
    return summary


def write_output_bag(out_dir: Path, kind: str, storage: str | None) -> dict[str, int]:
    """Rebuild the output recording from every ``json/*.json`` of ``out_dir``, in message order; it is written
    in ``.partial/`` and moved into place, so an interrupted run leaves the previous one. Returns messages per
    topic."""
    records = sorted((json.loads(p.read_text()) for p in (out_dir / "json").glob("*.json")),
                     key=lambda r: r["message_index"])
    final = output_bag_path(out_dir, kind)
    staging = out_dir / ".partial"
    _remove(staging)
    staging.mkdir()
    with BagWriter(staging / final.name, kind, storage) as writer:
        for record in records:
            writer.write(record["log_time_ns"], record["stamp_ns"], record["frame_id"], record["boxes"])
    _remove(final)
    (staging / final.name).rename(final)
    staging.rmdir()
    return dict(writer.counts)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
