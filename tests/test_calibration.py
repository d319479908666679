"""The cross-validated operating threshold and the reliability curve, on hand-made detections: counts, the mean-F1
choice, each fold's estimate made without that fold, and the bins of the reliability curve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tadp.core.evaluation import FrameAnnotations
from tadp.core.labels import lidar_predictions_to_objects
from tadp.export import calibration
from tadp.export.calibration import RealFold, ScoredSplit, reliability, sweep
from tadp.models.training.synth import KITTI_CALIBRATION

CARS = np.array([[12.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.1], [25.0, -4.0, -0.8, 4.2, 1.7, 1.5, -0.2]])
VAN = np.array([[18.0, 6.0, -0.7, 5.0, 1.9, 2.0, 0.0]])
NOWHERE = np.array([[40.0, 10.0, -0.8, 4.0, 1.7, 1.5, 0.0]])


def _labels(boxes: np.ndarray, names: list[str]) -> FrameAnnotations:
    objects = lidar_predictions_to_objects(boxes, np.ones(len(boxes)), np.arange(len(boxes)),
                                           dict(enumerate(names)), KITTI_CALIBRATION)
    for obj in objects:
        obj.truncated, obj.occluded, obj.score = 0.0, 0, None
    return FrameAnnotations.from_objects(objects)


def _split(scores: tuple[float, float, float, float]) -> ScoredSplit:
    """One frame: two cars and a van labelled; detections on car 1, car 2, the van and nowhere, with ``scores``."""
    gt = _labels(np.concatenate([CARS, VAN]), ["Car", "Car", "Van"])
    boxes = np.concatenate([CARS, VAN, NOWHERE])
    return ScoredSplit([gt], [(boxes, np.array(scores), np.zeros(4, np.int64))], [KITTI_CALIBRATION], ("Car",), 0.05)


def test_sweep_counts_by_hand():
    rows = sweep(_split((0.9, 0.4, 0.5, 0.6)), np.array([0.3, 0.45, 0.7, 0.95]))
    # found / false positives: the van's detection is neither; the one on nothing is false above its 0.6.
    assert [(r["found"], r["false_positives"]) for r in rows] == [(2, 1), (1, 1), (1, 0), (0, 0)]
    np.testing.assert_allclose([r["f1"] for r in rows], [0.8, 0.5, 2 / 3, 0.0], atol=1e-4)


def test_reliability_bins_count_cars_and_false_positives_not_similar_classes():
    rows = reliability(_split((0.95, 0.42, 0.55, 0.61)))
    by_bin = {(r["low"], r["high"]): r for r in rows}
    assert by_bin[(0.9, 1.0)] == {"low": 0.9, "high": 1.0, "detections": 1, "cars": 1, "precision": 1.0}
    assert by_bin[(0.6, 0.7)]["precision"] == 0.0
    assert by_bin[(0.5, 0.6)] == {"low": 0.5, "high": 0.6, "detections": 0, "cars": 0, "precision": None}
    assert by_bin[(0.4, 0.5)]["cars"] == 1
    assert rows[0]["low"] == 0.05 and sum(r["detections"] for r in rows) == 3


def test_calibrate_chooses_on_the_mean_f1_and_estimates_each_fold_without_it(monkeypatch, tmp_path):
    # Synthetic: both cars score high, the false one 0.6, so anything in (0.6, 0.8] is best there. Fold A's real
    # car scores 0.3 (a threshold above it loses it); fold B's false detection scores 0.35.
    synthetic = tmp_path / "synth"
    (synthetic / "velodyne").mkdir(parents=True)
    for i in range(2):
        (synthetic / "velodyne" / f"{i:06d}.bin").write_bytes(b"")
    splits = {"final.onnx": _split((0.9, 0.8, 0.5, 0.6)), "a.onnx": _split((0.9, 0.3, 0.5, 0.05)),
              "b.onnx": _split((0.9, 0.9, 0.5, 0.35))}
    monkeypatch.setattr(calibration, "score_split", lambda onnx, root, frames, threads: splits[Path(onnx).name])
    monkeypatch.setattr(calibration, "_sha256", lambda path: "0" * 64)
    folds = [RealFold(Path("a.onnx"), Path("real"), ("000001",)), RealFold(Path("b.onnx"), Path("real"), ("000002",))]
    record = calibration.calibrate("final.onnx", synthetic, folds, step=0.05)
    # F1 by hand. Synthetic: 0.8 up to 0.6, 1.0 in (0.6, 0.8], 2/3 to 0.9. Pooled real (4 cars): 0.8 at 0.05,
    # 8/9 in (0.05, 0.3], 0.75 at 0.35, 6/7 in (0.35, 0.9]. The mean peaks at 0.65: (1 + 6/7) / 2.
    assert record["value"] == pytest.approx(0.65)
    assert (record["at_value"]["synthetic"]["found"], record["at_value"]["synthetic"]["false_positives"]) == (2, 0)
    assert record["at_value"]["real_out_of_fold"]["found"] == 3
    a, b = record["cross_validation"]
    # Without fold A: synthetic and B agree on (0.6, 0.8]; at 0.65 A loses its 0.3 car.
    assert a["held_out"] == ["000001"] and a["threshold"] == pytest.approx(0.65)
    assert (a["found"], a["false_positives"]) == (1, 0)
    # Without fold B: A's 0.3 car wins, (0.8 + 1) / 2 at 0.1; there B's false 0.35 passes.
    assert b["held_out"] == ["000002"] and b["threshold"] == pytest.approx(0.1)
    assert (b["found"], b["false_positives"]) == (2, 1)
    assert record["folds"][0] == {"frames": ["000001"], "file": "a.onnx", "sha256": "0" * 64}
    assert sum(r["detections"] for r in record["reliability"]["real_out_of_fold"]) == 6


def test_calibrate_refuses_overlapping_folds(tmp_path):
    folds = [RealFold(Path("a.onnx"), Path("real"), ("000001",)), RealFold(Path("b.onnx"), Path("real"), ("000001",))]
    with pytest.raises(ValueError, match="more than one fold"):
        calibration.calibrate("final.onnx", tmp_path, folds)
