"""The operating score threshold, chosen on a held-out split and written into the file.

The graph keeps its own low threshold (the candidates it returns); the runtime applies the operating threshold to
a request that names none. It is the score that maximises F1 of the plain count of
:func:`tadp.core.evaluation.recall_summary` (labelled cars found at BEV IoU >= 0.5, one detection each, against
false positives) on a held-out split: the synthetic validation frames, never the real test frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx

from tadp.core.evaluation import FrameAnnotations, recall_summary
from tadp.core.kitti import Calibration, read_labels, read_points
from tadp.core.labels import lidar_predictions_to_objects
from tadp.core.pipeline import OPERATING_THRESHOLD_KEY, SCORE_CALIBRATION_KEY

__all__ = ["choose_operating_threshold", "threshold_sweep", "write_operating_threshold",
           "record_in_checkpoint", "f1_score"]


def f1_score(found: int, total: int, false_positives: int) -> float:
    """F1 of ``found`` of ``total`` labelled cars against ``false_positives``."""
    return 2 * found / max(2 * found + false_positives + total - found, 1)


def threshold_sweep(gts: list[FrameAnnotations], detections: list[tuple], class_names, calibs: list[Calibration],
                    candidates: np.ndarray) -> list[dict]:
    """For each candidate threshold: found, total, false positives and F1 of the detections that pass it.
    ``detections``: per frame ``(boxes [M, 7], scores [M], labels [M])`` after NMS, LiDAR frame."""
    rows = []
    for threshold in candidates:
        dts = []
        for (boxes, scores, labels), calib in zip(detections, calibs):
            keep = scores >= threshold
            dts.append(FrameAnnotations.from_objects(lidar_predictions_to_objects(
                boxes[keep], scores[keep], labels[keep], class_names, calib)))
        r = recall_summary(gts, dts, class_names[0])
        f1 = f1_score(r["found"], r["total"], r["false_positives"])
        rows.append({"threshold": round(float(threshold), 4), "found": r["found"], "total": r["total"],
                     "false_positives": r["false_positives"], "f1": f1})
    return rows


def choose_operating_threshold(onnx_path: str | Path, split: str | Path, threads: int = 2,
                               frames: int | None = None) -> dict:
    """Run the file on the split's frames (at the graph's threshold) and pick the F1-best operating threshold."""
    from tadp.runtime.detector import Detector

    split = Path(split)
    names = sorted(p.stem for p in (split / "velodyne").glob("*.bin"))[:frames]
    if not names:
        raise FileNotFoundError(f"no velodyne/*.bin under {split}")
    detector = Detector(onnx_path, threads=threads)
    post = detector.post
    detections, gts, calibs = [], [], []
    for name in names:
        result = detector.detect(read_points(split / "velodyne" / f"{name}.bin"), score_threshold=post.score_threshold)
        detections.append((result.array, result.scores, result.labels))
        gts.append(FrameAnnotations.from_objects(read_labels(split / "label_2" / f"{name}.txt")))
        calibs.append(Calibration.from_file(split / "calib" / f"{name}.txt"))
    candidates = np.round(np.arange(post.score_threshold, 0.951, 0.025), 4)
    sweep = threshold_sweep(gts, detections, post.class_names, calibs, candidates)
    best = max(sweep, key=lambda r: (r["f1"], -r["threshold"]))
    return {"value": best["threshold"], "chosen_on": str(split), "frames": len(names),
            "metric": "F1 of cars found at BEV IoU >= 0.5 against false positives", "at_value": best,
            "graph_threshold": post.score_threshold}


def write_operating_threshold(onnx_path: str | Path, record: dict, score_calibration: dict | None = None) -> None:
    """Record ``record`` (from :func:`choose_operating_threshold` or :func:`tadp.export.calibration.calibrate`)
    in the file's metadata, in place; with ``score_calibration`` (``{"slope", "offset", ...}``) the runtime's
    score map too. Without it a map the file already has stays: a threshold chosen on this file's scores
    (:func:`choose_operating_threshold`) is on that map's scale."""
    from .onnx_export import save_checked

    model = onnx.load(str(onnx_path))
    props = {p.key: p.value for p in model.metadata_props}
    props.update(_threshold_props(record, score_calibration))
    save_checked(model, onnx_path, props, check=False)  # only the metadata changed


def _threshold_props(record: dict, score_calibration: dict | None) -> dict[str, str]:
    props = {OPERATING_THRESHOLD_KEY: json.dumps(record)}
    if score_calibration is not None:
        props[SCORE_CALIBRATION_KEY] = json.dumps(score_calibration)
    return props


def record_in_checkpoint(checkpoint: str | Path, record: dict, score_calibration: dict | None = None) -> None:
    """Record the operating threshold (and the score map, where given) in a ``.safetensors`` checkpoint's
    metadata (tensors unchanged), so that every later ``tadp export`` of it carries them."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    checkpoint = Path(checkpoint)
    with safe_open(str(checkpoint), "pt") as f:
        metadata = dict(f.metadata() or {})
    tensors = load_file(str(checkpoint))
    metadata.update(_threshold_props(record, score_calibration))
    save_file(tensors, str(checkpoint), metadata=metadata)
