"""``tadp detect-batch``: a folder of clouds to one JSON (and KITTI label file) each, resumable, over a local
process pool or Ray Data (:mod:`tadp.runtime.batch`)."""

from __future__ import annotations

import json
import os
import sys
from functools import partial
from pathlib import Path

__all__ = ["main"]


def main(args) -> int:
    from tadp.runtime.batch import BatchOptions, LocalRunner, detect_batch

    if not Path(args.onnx).exists():
        raise SystemExit(f"tadp detect-batch: {args.onnx} does not exist; run `make export` or pass --onnx")
    if not Path(args.input_dir).is_dir():
        raise SystemExit(f"tadp detect-batch: {args.input_dir} is not a folder")
    if args.address and not args.ray:
        raise SystemExit("tadp detect-batch: --address needs --ray")
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError as error:
            raise SystemExit(f"tadp detect-batch: --ray needs Ray Data: pip install 'tadp[ray]' ({error})") from None
    workers = args.workers
    threads = args.threads or max(1, (os.cpu_count() or 1) // workers)
    calib = args.calib
    if calib is None and not args.no_labels:
        beside = Path(args.input_dir).resolve().parent / "calib"  # KITTI's layout: velodyne/ beside calib/
        calib = str(beside) if beside.is_dir() else None
    options = BatchOptions(model_path=str(args.onnx), threads=threads, runtime=args.runtime,
                           precision=args.precision, point_dim=args.point_dim,
                           calib_dir=None if args.no_labels else calib, score_threshold=args.score_threshold,
                           nms_iou=args.nms_iou, max_detections=args.max_detections)
    try:  # refuse a bad model here, in one line, not once per worker
        from tadp.runtime.detector import Detector

        Detector(options.model_path, threads=1, runtime=options.runtime, precision=options.precision)
    except Exception as error:  # the contract's, onnxruntime's and OpenVINO's own errors alike
        first_line = (str(error).strip().splitlines() or [""])[0][:300]
        raise SystemExit(f"tadp detect-batch: cannot load {args.onnx} ({type(error).__name__}: {first_line})") \
            from None
    progress = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        progress = partial(tqdm, desc="detect-batch", unit="cloud")
    try:
        if args.ray:
            from tadp.runtime.ray_batch import RayDataRunner

            runner = RayDataRunner(workers, args.address)
        else:
            runner = LocalRunner(workers)
        summary = detect_batch(args.input_dir, args.out, options, runner, overwrite=args.overwrite,
                               progress=progress)
    except (NotADirectoryError, ValueError) as error:
        raise SystemExit(f"tadp detect-batch: {error}") from None
    report = summary.as_dict()
    report["labels"] = options.calib_dir is not None
    print(json.dumps(report, indent=1))
    return 1 if summary.failed else 0
