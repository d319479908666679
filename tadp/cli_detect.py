"""``tadp detect``: files in, JSON (and optionally KITTI labels and bird's-eye pictures) out.

Both backends run through the one pipeline of :mod:`tadp.core.pipeline`; the torch backend (the reference on a
user's own clouds) is imported only when asked for, and uses the same default weights as ``tadp export``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tadp.core.cloud_formats import read_cloud

__all__ = ["main"]


def _pipeline(args):
    if args.backend == "torch":
        from tadp.models.backend import torch_pipeline

        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        config = getattr(args, "openpcdet_config", None)
        if config is not None:
            from tadp.models.build import CheckpointError
            from tadp.models.openpcdet import OpenPCDetConfigError

            try:
                return (torch_pipeline(args.preset, args.checkpoint, openpcdet_config=config),
                        f"torch:{Path(config).name}")
            except (OpenPCDetConfigError, CheckpointError) as error:
                raise SystemExit(f"tadp detect: {error}") from None
        return torch_pipeline(args.preset, args.checkpoint), f"torch:{args.preset}"
    from tadp.runtime.detector import Detector

    if not Path(args.onnx).exists():
        raise SystemExit(f"tadp detect: {args.onnx} does not exist; run `make export` or pass --onnx")
    try:
        detector = Detector(args.onnx, threads=args.threads, runtime=args.runtime, precision=args.precision)
    except (ImportError, ValueError) as error:  # openvino not installed; a precision the runtime lacks
        raise SystemExit(f"tadp detect: {error}") from error
    return detector, str(args.onnx)


def _calibration(calib_path: str | None, cloud: str):
    from tadp.core.kitti import Calibration

    if calib_path is None:
        raise SystemExit("tadp detect: --kitti-labels needs --calib (a KITTI calib file, or a folder of them)")
    calib = Path(calib_path)
    return Calibration.from_file(calib / f"{Path(cloud).stem}.txt" if calib.is_dir() else calib)


def main(args) -> int:
    pipeline, model_name = _pipeline(args)
    files = args.files
    iterator = files
    if len(files) > 1 and sys.stderr.isatty():
        from tqdm import tqdm

        iterator = tqdm(files, desc="detect", unit="cloud")
    extra = tuple(getattr(pipeline.backend, "point_columns", ())[4:])  # read after x, y, z, intensity
    results = []
    for path in iterator:
        points = read_cloud(path, point_dim=args.point_dim, extra_columns=extra)
        result = pipeline.detect(points, args.score_threshold, args.nms_iou, args.max_detections)
        results.append({"file": str(path), "num_points": result.num_points,
                        "num_points_dropped": result.num_points_dropped,
                        "boxes": [b.as_dict() for b in result.boxes]})
        if args.kitti_labels:
            out = Path(args.kitti_labels)
            out.mkdir(parents=True, exist_ok=True)
            (out / f"{Path(path).stem}.txt").write_text(result.kitti_labels(_calibration(args.calib, path)))
        if args.png:
            from tadp.core.pictures import draw_bev

            out = Path(args.png)
            out.mkdir(parents=True, exist_ok=True)
            draw_bev(points, result.boxes, out / f"{Path(path).stem}.png")
    text = json.dumps({"model": model_name, "backend": pipeline.backend.name, "weights": pipeline.backend.weights,
                       "precision": getattr(pipeline.backend, "precision", "f32"),
                       "results": results}, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    else:
        print(text)
    return 0
