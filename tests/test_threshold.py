"""The operating score threshold: chosen by F1 on a held-out split, carried from checkpoint to file, applied by the
runtime to requests that name none."""

from __future__ import annotations

import json

import numpy as np
import onnx
import torch

from tadp.core.evaluation import FrameAnnotations
from tadp.core.kitti import lidar_to_camera_boxes
from tadp.core.labels import lidar_predictions_to_objects
from tadp.export.threshold import record_in_checkpoint, threshold_sweep, write_operating_threshold
from tadp.models.training.synth import KITTI_CALIBRATION
from tadp.runtime.detector import Detector

CAR = np.array([[12.0, 1.0, -0.9, 3.9, 1.6, 1.5, 0.1], [25.0, -4.0, -0.8, 4.2, 1.7, 1.5, -0.2]])


def _ground_truth() -> FrameAnnotations:
    # The labelled cars as the label files give them (camera frame), through the same converter the runtime uses.
    objects = lidar_predictions_to_objects(CAR, np.ones(2), np.zeros(2, np.int64), ("Car",), KITTI_CALIBRATION)
    for obj in objects:
        obj.truncated, obj.occluded, obj.score = 0.0, 0, None
    assert len(objects) == 2 and np.allclose(objects[0].location, lidar_to_camera_boxes(CAR, KITTI_CALIBRATION)[0, :3])
    return FrameAnnotations.from_objects(objects)


def test_sweep_counts_found_and_false_positives_by_hand():
    # Both cars found with 0.8 and 0.5; one false positive far from both with 0.3.
    boxes = np.concatenate([CAR, [[40.0, 10.0, -0.8, 4.0, 1.7, 1.5, 0.0]]])
    detections = [(boxes, np.array([0.8, 0.5, 0.3]), np.zeros(3, np.int64))]
    rows = threshold_sweep([_ground_truth()], detections, ("Car",), [KITTI_CALIBRATION],
                           np.array([0.2, 0.4, 0.6, 0.9]))
    counts = [(r["found"], r["false_positives"]) for r in rows]
    assert counts == [(2, 1), (2, 0), (1, 0), (0, 0)]
    # F1 = 2 found / (2 found + false positives + missed): 4/5, 1, 2/3, 0.
    np.testing.assert_allclose([r["f1"] for r in rows], [0.8, 1.0, 2 / 3, 0.0])


def test_operating_threshold_travels_from_checkpoint_to_runtime(shipped_onnx, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    from tadp.models import build_model

    model = build_model("tiny", seed=0)
    checkpoint = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(checkpoint),
              metadata={"preset": "tiny"})
    record = {"value": 0.35, "chosen_on": "runs/synth/val", "frames": 200}
    record_in_checkpoint(checkpoint, record)
    loaded = build_model("tiny", checkpoint)  # the tensors are unchanged by the record
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0)
    with safe_open(str(checkpoint), "pt") as f:
        assert json.loads(f.metadata()["tadp.operating_threshold"]) == record
    # The shipped checkpoint carries the record `tadp export --record-in-checkpoint` wrote into it; the session's
    # file, exported from that checkpoint, carries it on, and the runtime applies it.
    path, shipped = shipped_onnx
    assert shipped is not None, "the shipped checkpoint is committed"
    with safe_open(str(shipped), "pt") as f:
        recorded = json.loads(f.metadata()["tadp.operating_threshold"])
    props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    assert json.loads(props["tadp.operating_threshold"]) == recorded
    assert Detector(path, threads=1).post.operating_threshold == recorded["value"]


def test_runtime_applies_the_operating_threshold(shipped_onnx, kitti_dir, tmp_path):
    import shutil

    from support import load_frame

    path = tmp_path / "model.onnx"
    shutil.copy(shipped_onnx[0], path)
    points = load_frame(kitti_dir, "000008")
    before = Detector(path, threads=1)
    everything = before.detect(points, score_threshold=before.post.score_threshold)  # all the graph returns
    assert len(everything.scores) >= 2, "the shipped model finds at least two boxes on 000008"
    # Between the best and the worst kept score: the operating threshold must cut some boxes, not all.
    cut = float((everything.scores.max() + everything.scores.min()) / 2)
    write_operating_threshold(path, {"value": cut, "chosen_on": "test", "frames": 0})
    detector = Detector(path, threads=1)
    assert detector.post.operating_threshold == cut
    default = detector.detect(points)
    assert 0 < len(default.scores) < len(everything.scores) and (default.scores >= cut).all()
    np.testing.assert_array_equal(default.scores, everything.scores[everything.scores >= cut])
    # A request that names a threshold gets that one (never below the graph's own).
    explicit = detector.detect(points, score_threshold=detector.post.score_threshold)
    np.testing.assert_array_equal(explicit.scores, everything.scores)
