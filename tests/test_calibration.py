"""The cross-validated operating threshold and the reliability curve, on hand-made detections: counts, the mean-F1
choice, each fold's estimate made without that fold, and the bins of the reliability curve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tadp.core.evaluation import FrameAnnotations
from tadp.core.labels import lidar_predictions_to_objects
from tadp.export import calibration
from tadp.core.pipeline import ScoreCalibration
from tadp.export.calibration import RealFold, ScoredSplit, fit_score_calibration, reliability, sweep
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


def _calibrated(monkeypatch, tmp_path, splits: dict) -> tuple[dict, dict]:
    synthetic = tmp_path / "synth"
    (synthetic / "velodyne").mkdir(parents=True, exist_ok=True)
    (synthetic / "velodyne" / "000000.bin").write_bytes(b"")
    monkeypatch.setattr(calibration, "score_split", lambda onnx, root, frames, threads: splits[Path(onnx).name])
    monkeypatch.setattr(calibration, "_sha256", lambda path: "0" * 64)
    folds = [RealFold(Path("a.onnx"), Path("real"), ("000001",)), RealFold(Path("b.onnx"), Path("real"), ("000002",))]
    return calibration.calibrate("final.onnx", synthetic, folds, step=0.05)


def test_calibrate_chooses_on_the_mean_f1_of_the_calibrated_scores(monkeypatch, tmp_path):
    splits = {"final.onnx": _split((0.9, 0.8, 0.5, 0.6)), "a.onnx": _split((0.9, 0.3, 0.5, 0.05)),
              "b.onnx": _split((0.9, 0.9, 0.5, 0.35))}
    record, score_map = _calibrated(monkeypatch, tmp_path, splits)
    mapping = ScoreCalibration(score_map["slope"], score_map["offset"])
    assert mapping == fit_score_calibration([splits["final.onnx"], splits["a.onnx"] + splits["b.onnx"]])
    # The choice, recomputed from the public pieces: the candidates from the mapped graph threshold up, the mean
    # of the synthetic F1 and the pooled real F1, the lowest of the best.
    floor = round(float(mapping(np.array([0.05]))[0]), 4)
    grid = np.round(np.arange(0.05, 0.951, 0.05), 4)
    candidates = np.concatenate([[floor], grid[grid > floor]])
    synth = sweep(splits["final.onnx"].mapped(mapping), candidates)
    real = sweep((splits["a.onnx"] + splits["b.onnx"]).mapped(mapping), candidates)
    means = [(s["f1"] + r["f1"]) / 2 for s, r in zip(synth, real)]
    assert record["value"] == pytest.approx(candidates[int(np.argmax(means))])
    assert record["value"] >= floor
    assert record["at_value"]["synthetic"] == synth[int(np.argmax(means))]
    assert record["folds"][0] == {"frames": ["000001"], "file": "a.onnx", "sha256": "0" * 64}
    assert sum(r["detections"] for r in record["reliability"]["real_out_of_fold_uncalibrated"]) == 6


def test_each_fold_is_estimated_by_choices_made_without_it(monkeypatch, tmp_path):
    base = {"final.onnx": _split((0.9, 0.8, 0.5, 0.6)), "a.onnx": _split((0.9, 0.3, 0.5, 0.05)),
            "b.onnx": _split((0.9, 0.9, 0.5, 0.35))}
    record, _ = _calibrated(monkeypatch, tmp_path, base)
    # Fold A's own scores changed: its estimate's map and threshold stay (made without it), its counts follow.
    changed, _ = _calibrated(monkeypatch, tmp_path, {**base, "a.onnx": _split((0.2, 0.15, 0.5, 0.95))})
    a, a_changed = record["cross_validation"][0], changed["cross_validation"][0]
    assert (a["slope"], a["offset"], a["threshold"]) == (a_changed["slope"], a_changed["offset"],
                                                         a_changed["threshold"])
    assert (a["found"], a["false_positives"]) != (a_changed["found"], a_changed["false_positives"])
    # ... while fold B's estimate, made with fold A, moves.
    assert record["cross_validation"][1]["slope"] != changed["cross_validation"][1]["slope"]


def test_platt_fit_recovers_a_known_map_and_weighs_each_split_once():
    rng = np.random.default_rng(0)
    true = ScoreCalibration(2.0, 1.0)
    scores = rng.uniform(0.02, 0.98, 20000)
    found = rng.random(len(scores)) < true(scores)

    class Outcomes:  # a split reduced to what the fit reads
        def __init__(self, s, f):
            self.s, self.f = s, f

        def outcomes(self):
            return self.s, self.f

    fit = fit_score_calibration([Outcomes(scores, found)], ridge=0.0)
    assert fit.slope == pytest.approx(2.0, abs=0.1) and fit.offset == pytest.approx(1.0, abs=0.1)
    # A split repeated ten times weighs as much as once: each split counts as one.
    small = Outcomes(scores[:200], found[:200])
    once = fit_score_calibration([Outcomes(scores, found), small])
    tenfold = fit_score_calibration([Outcomes(scores, found), Outcomes(np.tile(small.s, 10), np.tile(small.f, 10))])
    assert once.slope == pytest.approx(tenfold.slope, rel=1e-6) and once.offset == pytest.approx(tenfold.offset,
                                                                                                 rel=1e-6)
    # Perfectly separated scores stay finite (the ridge), and the map is monotone.
    separated = fit_score_calibration([Outcomes(np.array([0.1, 0.2, 0.6, 0.7]), np.array([False, False, True, True]))])
    assert np.isfinite([separated.slope, separated.offset]).all() and separated.slope > 0
    grid = np.linspace(0.01, 0.99, 50)
    assert (np.diff(separated(grid)) > 0).all()
    np.testing.assert_allclose(ScoreCalibration(1.0, 0.0)(grid), grid, atol=1e-6)


def test_the_runtime_reports_calibrated_scores_and_thresholds(shipped_onnx, tmp_path, kitti_dir):
    import shutil

    from tadp.core.kitti import read_points
    from tadp.export.threshold import write_operating_threshold
    from tadp.runtime.detector import Detector

    path = tmp_path / "calibrated.onnx"
    shutil.copy(shipped_onnx[0], path)
    points = read_points(kitti_dir / "velodyne" / "000008.bin")
    # The identity map first (the shipped file carries its own): the graph's scores as they come.
    write_operating_threshold(path, {"value": 0.1}, {"kind": "platt", "slope": 1.0, "offset": 0.0})
    raw = Detector(path, threads=1)
    assert raw.post.score_threshold == pytest.approx(raw.metadata.raw_post.score_threshold, abs=1e-6)
    write_operating_threshold(path, {"value": 0.6}, {"kind": "platt", "slope": 2.0, "offset": 1.0})
    calibrated = Detector(path, threads=1)
    mapping = ScoreCalibration(2.0, 1.0)
    assert calibrated.post.score_threshold == pytest.approx(float(mapping(np.array([raw.post.score_threshold]))[0]))
    low = raw.detect(points, score_threshold=raw.post.score_threshold)
    mapped = calibrated.detect(points, score_threshold=calibrated.post.score_threshold)
    np.testing.assert_allclose(mapped.scores, mapping(low.scores), rtol=1e-6)
    np.testing.assert_array_equal(mapped.array, low.array)  # monotone: the same boxes in the same order
    default = calibrated.detect(points)  # the operating threshold, on the calibrated scale
    assert (default.scores >= 0.6).all() and len(default.scores) == int((mapping(low.scores) >= 0.6).sum())
    # A threshold written again without a map keeps the map: it was chosen on these (calibrated) scores.
    write_operating_threshold(path, {"value": 0.3})
    assert Detector(path, threads=1).post.score_calibration == mapping


def test_calibrate_refuses_overlapping_folds(tmp_path):
    folds = [RealFold(Path("a.onnx"), Path("real"), ("000001",)), RealFold(Path("b.onnx"), Path("real"), ("000001",))]
    with pytest.raises(ValueError, match="more than one fold"):
        calibration.calibrate("final.onnx", tmp_path, folds)
