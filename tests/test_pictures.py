"""What a person looks at: the bird's-eye PNG (ground truth, detections, grid, legend) and the Rerun recording,
each read back and checked against the detections and labels they were drawn from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tadp.cli import main
from tadp.core.kitti import Calibration, ground_truth_boxes
from tadp.core.pictures import CLASS_COLOURS, GROUND_TRUTH_COLOUR, picture_ranges, to_pixel

FRAMES = ("000008", "000003")


@pytest.fixture(scope="module")
def detected(shipped_onnx, kitti_dir, tmp_path_factory):
    """``tadp detect`` with --png, --rerun and --labels on two real frames: (folder, its JSON)."""
    out = tmp_path_factory.mktemp("pictures")
    files = [str(kitti_dir / "velodyne" / f"{f}.bin") for f in FRAMES]
    main(["detect", *files, "--onnx", str(shipped_onnx[0]), "--threads", "1", "--json", str(out / "detect.json"),
          "--png", str(out / "png"), "--rerun", str(out / "drive.rrd"), "--labels", str(kitti_dir / "label_2"),
          "--calib", str(kitti_dir / "calib")])
    return out, json.loads((out / "detect.json").read_text())


def _edge_midpoints(box: dict) -> list[tuple[float, float]]:
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    return [(box["x"] + dx * c - dy * s, box["y"] + dx * s + dy * c)
            for dx, dy in ((box["l"] / 2, 0), (-box["l"] / 2, 0), (0, box["w"] / 2), (0, -box["w"] / 2))]


def _has_colour_near(image: np.ndarray, column: float, row: float, colour, reach: int = 2) -> bool:
    r, c = int(round(row)), int(round(column))
    patch = image[max(r - reach, 0): r + reach + 1, max(c - reach, 0): c + reach + 1].reshape(-1, 3).astype(int)
    return bool((np.abs(patch - np.array(colour)).max(axis=1) <= 8).any())


def test_bev_picture_draws_detections_and_ground_truth_where_they_are(detected, kitti_dir):
    from PIL import Image

    out, report = detected
    for frame, result in zip(FRAMES, report["results"]):
        image = np.asarray(Image.open(out / "png" / f"{frame}.png").convert("RGB"))
        points = np.fromfile(kitti_dir / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
        x_range, y_range = picture_ranges(points)
        assert image.shape == ((x_range[1] - x_range[0]) * 10, (y_range[1] - y_range[0]) * 10, 3)
        truth, kinds = ground_truth_boxes(kitti_dir / "label_2" / f"{frame}.txt",
                                          Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt"))
        assert len(kinds) > 0
        boxes = {"detection": (result["boxes"], CLASS_COLOURS[0]),
                 "ground truth": ([dict(zip(("x", "y", "z", "l", "w", "h", "yaw"), b)) for b in truth],
                                  GROUND_TRUTH_COLOUR)}
        drawn = 0
        everything = [b for items, _ in boxes.values() for b in items]
        for what, (items, colour) in boxes.items():
            for box in items:
                if not (x_range[0] + 2 < box["x"] < x_range[1] - 2 and y_range[0] + 2 < box["y"] < y_range[1] - 2):
                    continue
                # A box's outline is drawn over its points: its colour at the middle of at least three of its
                # four edges; at least one where another box lies on it (a detection over its labelled car).
                covered = any(b is not box and np.hypot(b["x"] - box["x"], b["y"] - box["y"]) < box["l"]
                              for b in everything)
                hits = sum(_has_colour_near(image, *to_pixel(x, y, x_range, y_range, 10.0), colour)
                           for x, y in _edge_midpoints(box))
                assert hits >= (1 if covered else 3), (frame, what, box)
                drawn += 1
        assert drawn >= len(kinds) // 2
        # Points are drawn in the height ramp, the ground dark, the scale bar white at the bottom left.
        assert (image.reshape(-1, 3).max(axis=1) > 60).mean() > 0.005
        assert (image[-20:-15, 16:116] > 200).all()


def test_rerun_recording_holds_points_detections_and_ground_truth_per_frame(detected, kitti_dir):
    pytest.importorskip("rerun", reason="Rerun recordings need rerun-sdk: pip install 'tadp[rerun]'")
    from rerun.chunk import RrdReader

    out, report = detected
    rows: dict[str, dict[int, dict]] = {}
    for chunk in RrdReader(out / "drive.rrd").stream():
        batch = chunk.to_record_batch()
        if "frame" not in batch.schema.names:
            continue
        table = batch.to_pydict()
        for k, frame in enumerate(table["frame"]):
            rows.setdefault(str(chunk.entity_path), {})[frame] = {n: v[k] for n, v in table.items()}
    assert set(rows) == {"/lidar/points", "/lidar/detections", "/lidar/ground_truth"}
    for index, (frame, result) in enumerate(zip(FRAMES, report["results"])):
        points = rows["/lidar/points"][index]["Points3D:positions"]
        assert len(points) == result["num_points"] - result["num_points_dropped"]
        detections = rows["/lidar/detections"][index]
        assert len(detections["Boxes3D:centers"]) == len(result["boxes"])
        np.testing.assert_allclose(np.array(detections["Boxes3D:centers"]).reshape(-1, 3),
                                   [[b["x"], b["y"], b["z"]] for b in result["boxes"]], atol=1e-5)
        assert list(detections["Boxes3D:labels"]) == [f"{b['label']} {b['score']:.2f}" for b in result["boxes"]]
        truth, kinds = ground_truth_boxes(kitti_dir / "label_2" / f"{frame}.txt",
                                          Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt"))
        assert list(rows["/lidar/ground_truth"][index]["Boxes3D:labels"]) == kinds
        np.testing.assert_allclose(np.array(rows["/lidar/ground_truth"][index]["Boxes3D:half_sizes"]).reshape(-1, 3),
                                   truth[:, 3:6] / 2, atol=1e-5)


def test_detect_batch_records_a_folder_with_its_json_boxes(shipped_onnx, kitti_dir, tmp_path, capsys):
    pytest.importorskip("rerun", reason="Rerun recordings need rerun-sdk: pip install 'tadp[rerun]'")
    import shutil

    from rerun.chunk import RrdReader

    clouds = tmp_path / "velodyne"
    clouds.mkdir()
    for frame in FRAMES:
        shutil.copy(kitti_dir / "velodyne" / f"{frame}.bin", clouds / f"{frame}.bin")
    out = tmp_path / "out"
    assert main(["detect-batch", str(clouds), "--out", str(out), "--onnx", str(shipped_onnx[0]), "--threads", "1",
                 "--no-labels", "--rerun", str(tmp_path / "batch.rrd"), "--labels", str(kitti_dir / "label_2"),
                 "--calib", str(kitti_dir / "calib")]) == 0
    assert json.loads(capsys.readouterr().out)["rerun"] == str(tmp_path / "batch.rrd")
    counts: dict[str, dict[int, int]] = {}
    for chunk in RrdReader(tmp_path / "batch.rrd").stream():
        table = chunk.to_record_batch().to_pydict()
        if "Boxes3D:centers" in table:
            for frame, centres in zip(table["frame"], table["Boxes3D:centers"]):
                counts.setdefault(str(chunk.entity_path), {})[frame] = len(centres)
    for index, frame in enumerate(sorted(FRAMES)):  # the folder's clouds in name order
        boxes = json.loads((out / "json" / f"{frame}.json").read_text())["boxes"]
        assert counts["/lidar/detections"][index] == len(boxes)
        kinds = ground_truth_boxes(kitti_dir / "label_2" / f"{frame}.txt",
                                   Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt"))[1]
        assert counts["/lidar/ground_truth"][index] == len(kinds)
