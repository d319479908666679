"""``tadp detect``: files in, JSON (and optionally KITTI labels and bird's-eye pictures) out."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .detector import Box, Detector
from .nms import rotated_nms
from .pointcloud_io import read_cloud

__all__ = ["main"]


class _TorchBackend:
    """The PyTorch model as the reference on a user's own clouds (torch imported only here)."""

    def __init__(self, preset: str, checkpoint: str | None, threads: int | None):
        import torch

        from tadp.models import build_model

        if threads:
            torch.set_num_threads(threads)
        self.torch = torch
        self.model = build_model(preset, checkpoint)
        self.class_names = self.model.config.class_names
        self.post = self.model.config.post

    def detect(self, points, score_threshold=None, nms_iou=None, max_detections=None):
        from .detector import DetectionResult, as_points

        cloud = as_points(points)
        with self.torch.no_grad():
            boxes, scores, labels = (t.numpy() for t in self.model.predict(self.torch.from_numpy(cloud)))
        if score_threshold is not None:
            keep = scores >= score_threshold
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        keep = rotated_nms(boxes, scores, self.post.nms_iou if nms_iou is None else nms_iou,
                           self.post.max_detections if max_detections is None else max_detections)
        return DetectionResult([Box(*(float(v) for v in boxes[i]), float(scores[i]), int(labels[i]),
                                    self.class_names[int(labels[i])]) for i in keep], len(cloud))


def main(args) -> int:
    if args.backend == "torch":
        backend = _TorchBackend(args.preset, args.checkpoint, args.threads)
        model_name = f"torch:{args.preset}"
    else:
        if not Path(args.onnx).exists():
            raise SystemExit(f"tadp detect: {args.onnx} does not exist; run `make export` or pass --onnx")
        backend = Detector(args.onnx, threads=args.threads)
        model_name = str(args.onnx)
    files = args.files
    iterator = files
    if len(files) > 1 and sys.stderr.isatty():
        from tqdm import tqdm

        iterator = tqdm(files, desc="detect", unit="cloud")
    results = []
    for path in iterator:
        points = read_cloud(path, point_dim=args.point_dim)
        result = backend.detect(points, args.score_threshold, args.nms_iou, args.max_detections)
        results.append({"file": str(path), "num_points": result.num_points,
                        "boxes": [b.as_dict() for b in result.boxes]})
        if args.kitti_labels:
            from .labels_out import write_kitti_predictions

            write_kitti_predictions(path, result.boxes, args.kitti_labels, args.calib)
        if args.png:
            from .bev_picture import draw_bev

            out = Path(args.png)
            out.mkdir(parents=True, exist_ok=True)
            draw_bev(points, result.boxes, out / f"{Path(path).stem}.png")
    text = json.dumps({"model": model_name, "results": results}, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    else:
        print(text)
    return 0
