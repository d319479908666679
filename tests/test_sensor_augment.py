"""Augmentations for real sensors (ground-truth sampling, beam and point dropout, reflectance) and the scan
statistics that compare the generator with real frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tadp.core.geometry import bev_overlap
from tadp.models.training.dataset import KittiDataset, Sample
from tadp.models.training.scan_stats import RANGE_BANDS, scan_stats
from tadp.models.training.sensor_augment import (ObjectDatabase, SensorNoise, beam_index, points_in_boxes,
                                                 sensor_noise)
from tadp.models.training.synth import ELEVATIONS, write_dataset


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_dataset(root, 6, seed=321, progress=False)
    return root


def _rays(beams: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points on the given beams at random azimuths and ranges, with 2 cm range noise, and a reflectance."""
    azimuth = rng.uniform(-math.pi / 2, math.pi / 2, len(beams))
    distance = rng.uniform(3, 80, len(beams)) + rng.normal(0, 0.02, len(beams))
    el = ELEVATIONS[beams]
    xyz = np.stack([np.cos(el) * np.cos(azimuth), np.cos(el) * np.sin(azimuth), np.sin(el)], 1) * distance[:, None]
    return np.concatenate([xyz, rng.uniform(0, 0.95, (len(beams), 1))], 1).astype(np.float32)


def test_beam_index_recovers_the_laser_of_each_point():
    rng = np.random.default_rng(0)
    beams = rng.integers(0, 64, 5000)
    np.testing.assert_array_equal(beam_index(_rays(beams, rng), ELEVATIONS), beams)


def test_beam_dropout_keeps_exactly_one_parity_of_beams():
    rng = np.random.default_rng(1)
    beams = rng.integers(0, 64, 4000)
    points = _rays(beams, rng)
    sample = Sample("f", points, np.zeros((0, 7), np.float32), np.zeros(0, np.int64), np.zeros((0, 7), np.float32))
    only_beams = SensorNoise(beam_dropout=1.0, point_dropout=(0.0, 0.0), reflectance_scale=(1.0, 1.0),
                             reflectance_noise=0.0)
    out = sensor_noise(sample, np.random.default_rng(2), only_beams, ELEVATIONS)
    kept_beams = beam_index(out.points, ELEVATIONS)
    assert len(set(kept_beams % 2)) == 1
    parity = kept_beams[0] % 2
    assert len(out.points) == int((beams % 2 == parity).sum())
    np.testing.assert_array_equal(out.points, points[beams % 2 == parity])  # reflectance untouched too
    # Without elevations (an unknown sensor) no beam is dropped.
    assert len(sensor_noise(sample, np.random.default_rng(2), only_beams, None).points) == len(points)


def test_point_dropout_and_reflectance_scale():
    rng = np.random.default_rng(3)
    points = _rays(rng.integers(0, 64, 20000), rng)
    sample = Sample("f", points, np.zeros((0, 7), np.float32), np.zeros(0, np.int64), np.zeros((0, 7), np.float32))
    noise = SensorNoise(beam_dropout=0.0, point_dropout=(0.3, 0.3), reflectance_scale=(2.0, 2.0),
                        reflectance_noise=0.0)
    out = sensor_noise(sample, np.random.default_rng(4), noise, ELEVATIONS)
    assert abs(len(out.points) / len(points) - 0.7) < 0.02
    # The kept points are unmoved and their reflectance doubled, clipped below 1.
    index = {tuple(p[:3]): p[3] for p in points}
    original = np.array([index[tuple(p[:3])] for p in out.points])
    np.testing.assert_allclose(out.points[:, 3], np.clip(2 * original, 0, 0.99), rtol=1e-6)


def test_points_in_boxes_by_hand():
    # A 4 x 2 x 1.5 m box at (10, 0, 0) turned a quarter: its length now runs along y.
    box = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]])
    points = np.array([[10, 1.9, 0], [10, -1.9, 0.7], [10.9, 0, 0], [11.1, 0, 0], [10, 2.1, 0], [10, 0, 0.8]])
    np.testing.assert_array_equal(points_in_boxes(points, box)[0], [True, True, True, False, False, False])
    assert points_in_boxes(points, np.zeros((0, 7))).shape == (0, 6)


def test_ground_truth_sampling_pastes_without_collisions(synth_dir):
    dataset = KittiDataset(synth_dir)
    database = ObjectDatabase.from_dataset(dataset)
    assert len(database) > 10 and all(len(p) >= 5 for p in database.points)
    pasted_any = False
    for i in range(len(dataset)):
        sample = dataset[i]
        out = database.paste(sample, np.random.default_rng(i), target=len(sample.gt_boxes) + 6)
        old, new = len(sample.gt_boxes), out.gt_boxes[len(sample.gt_boxes):]
        assert len(out.gt_boxes) <= old + 6 and len(out.gt_labels) == len(out.gt_boxes)
        np.testing.assert_array_equal(out.gt_boxes[:old], sample.gt_boxes)
        np.testing.assert_array_equal(out.ignore_boxes, sample.ignore_boxes)
        if not len(new):
            continue
        pasted_any = True
        # No pasted box overlaps a box of the frame (learned or ignored) or another pasted box.
        existing = np.concatenate([sample.gt_boxes, sample.ignore_boxes]).astype(np.float64)
        if len(existing):
            assert bev_overlap(new.astype(np.float64), existing).max() == 0
        among = bev_overlap(new.astype(np.float64), new.astype(np.float64))
        np.fill_diagonal(among, 0)
        assert among.max() == 0
        # Inside each pasted box lie exactly the pasted object's points: the scene's were cleared.
        for box in new:
            k = int(np.nonzero((database.boxes == box).all(axis=1))[0][0])
            inside = out.points[points_in_boxes(out.points, box[None])[0]]
            assert sorted(map(tuple, inside)) == sorted(map(tuple, database.points[k]))
        # Scene points away from the pasted boxes are all still there.
        grown = new.copy()
        grown[:, 3:6] += 0.2
        away = sample.points[~points_in_boxes(sample.points, grown).any(axis=0)]
        assert len(out.points) == len(away) + sum(
            len(database.points[int(np.nonzero((database.boxes == b).all(axis=1))[0][0])]) for b in new)
    assert pasted_any
    # A frame that already holds the target is left alone.
    sample = dataset[0]
    assert database.paste(sample, np.random.default_rng(0), target=len(sample.gt_boxes)) is sample


def _count_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """Independent of the module: the point expressed in the box frame by an explicit rotation matrix."""
    c, s = math.cos(box[6]), math.sin(box[6])
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    local = (points[:, :3].astype(np.float64) - box[:3]) @ rotation
    return int((np.abs(local) <= np.asarray(box[3:6]) / 2).all(axis=1).sum())


def test_scan_stats_counts_what_a_direct_count_gives(synth_dir, kitti_dir):
    from tadp.core.kitti import Calibration, camera_to_lidar_boxes, fov_mask, read_labels, read_points

    stats = scan_stats(synth_dir)
    expected: dict[str, list[int]] = {band: [] for band in stats.car_points}
    bands = list(stats.car_points)
    for name in sorted(p.stem for p in (synth_dir / "velodyne").glob("*.bin")):
        calib = Calibration.from_file(synth_dir / "calib" / f"{name}.txt")
        points = read_points(synth_dir / "velodyne" / f"{name}.bin")
        points = points[fov_mask(points, calib)]
        for obj in read_labels(synth_dir / "label_2" / f"{name}.txt"):
            if obj.type == "Car":
                box = camera_to_lidar_boxes(obj.camera_box[None], calib)[0]
                band = int(np.searchsorted(RANGE_BANDS, np.hypot(box[0], box[1]), side="right")) - 1
                if 0 <= band < len(bands):
                    expected[bands[band]].append(_count_in_box(points, box))
    assert {k: sorted(v) for k, v in stats.car_points.items()} == {k: sorted(v) for k, v in expected.items()}
    assert 0.2 < np.mean(stats.ground_share) < 0.9
    assert stats.reflectance_hist.sum() == sum(stats.points_per_frame)
    real = scan_stats(kitti_dir)
    assert real.frames == 7 and sum(real.cars_per_frame) == 11 and real.occlusion.sum() == 11
    assert "points per car, 0-10 m (median, n)" in real.summary()
    # 8 of the 11 real cars lie 5-45 m away with 30 points or more; every shape statistic counts each of them.
    assert {key: len(values) for key, values in real.car_shape.items()} == dict.fromkeys(real.car_shape, 8)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.0])
def test_car_shape_of_hand_placed_points(yaw):
    from tadp.models.training.scan_stats import car_shape

    # A 4 x 2 x 1.5 m car box centred 20 m ahead, bottom at z = -1.5; 40 points written in the box frame
    # (along, across, height above the bottom, reflectance), then turned by the box's yaw.
    local = np.array([[1.9, 0.0, 1.2, 0.0]] * 10      # end face, upper (1.2 / 1.5 = 0.8), 0.1 m inside, dark
                     + [[0.0, 0.7, 0.6, 0.9]] * 10    # side, middle (0.4), 0.3 m inside, bright
                     + [[-1.5, -0.5, 0.3, 0.2]] * 10  # lower (0.2), inside by min(0.5, 0.5) = 0.5
                     + [[0.5, 0.2, 0.1, 0.04]] * 5    # below 0.25 m: not a body point; lower, dark
                     + [[0.5, 0.2, 0.05, 0.04]] * 5)  # the same, and within 0.1 m of the bottom
    c, s = math.cos(yaw), math.sin(yaw)
    box = np.array([20.0 * c, 20.0 * s, -0.75, 4.0, 2.0, 1.5, yaw])
    points = np.stack([box[0] + local[:, 0] * c - local[:, 1] * s, box[1] + local[:, 0] * s + local[:, 1] * c,
                       -1.5 + local[:, 2], local[:, 3]], axis=1).astype(np.float32)
    shape = car_shape(points, box)
    assert shape["upper"] == pytest.approx(0.25) and shape["lower"] == pytest.approx(0.5)
    assert shape["dark"] == pytest.approx(0.5) and shape["bright"] == pytest.approx(0.25)
    assert shape["inset"] == pytest.approx(0.3, abs=1e-5)  # median of 0.1 x 10, 0.3 x 10, 0.5 x 10
    assert shape["bottom"] == pytest.approx(0.125)
    assert car_shape(points[:29], box) is None  # too few points
    far = box.copy()
    far[:2] *= 3  # 60 m away
    assert car_shape(points, far) is None


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.0])
def test_face_pyramid_by_hand(yaw):
    from tadp.models.training.sensor_augment import face_pyramid

    # A 4 x 2 x 1.5 m box; one point near the centre of each face, written in the box frame, then turned.
    local = np.array([[1.8, 0.1, 0.0], [-1.8, -0.1, 0.1], [0.2, 0.9, 0.0], [-0.2, -0.9, 0.1],
                      [0.3, 0.1, 0.7], [-0.3, 0.1, -0.7],
                      [1.5, 0.0, 0.5]])  # 1.5 / 2 = 0.75 along against 0.5 / 0.75 = 0.67 up: the front pyramid
    c, s = math.cos(yaw), math.sin(yaw)
    box = np.array([10.0, -3.0, -0.9, 4.0, 2.0, 1.5, yaw])
    points = np.stack([box[0] + local[:, 0] * c - local[:, 1] * s, box[1] + local[:, 0] * s + local[:, 1] * c,
                       box[2] + local[:, 2]], axis=1)
    assert face_pyramid(points, box).tolist() == [0, 1, 2, 3, 4, 5, 0]


def test_object_dropout_thins_and_empties_one_pyramid_of_chosen_boxes_only():
    from tadp.models.training.sensor_augment import face_pyramid, object_dropout

    rng = np.random.default_rng(3)
    boxes = np.array([[10.0, 0.0, -0.9, 4.0, 2.0, 1.5, 0.3], [20.0, 5.0, -0.9, 4.0, 2.0, 1.5, -1.0]])
    # Points scattered around each box (some fall outside the turned box: points_in_boxes decides membership).
    inside = [box[:3] + rng.uniform(-0.45, 0.45, (600, 3)) * box[3:6] for box in boxes]
    background = rng.uniform([0, -20, -2], [40, 20, 1], (500, 3))
    xyz = np.concatenate(inside + [background])
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)
    sample = Sample("x", points, boxes, np.zeros(2, np.int64), np.zeros((0, 7)))
    member = points_in_boxes(points, boxes)

    untouched = object_dropout(sample, np.random.default_rng(0), SensorNoise(object_dropout=0.0))
    assert untouched is sample
    out = object_dropout(sample, np.random.default_rng(0), SensorNoise(object_dropout=1.0,
                                                                       object_thinning=(0.0, 0.0)))
    assert out.gt_boxes is boxes and out.gt_labels is sample.gt_labels
    kept = {tuple(p) for p in out.points}
    outside = points[~member.any(axis=0)]
    assert all(tuple(p) in kept for p in outside), "points outside every box stay"
    for box, mask in zip(boxes, member):
        faces = face_pyramid(points[mask], box)
        left = np.array([tuple(p) in kept for p in points[mask]])
        emptied = set(faces[~left].tolist())
        assert len(emptied) == 1, "without thinning, exactly one pyramid loses its points"
        assert (left == (faces != emptied.pop())).all()
    # Thinning alone removes about the drawn share: here 40 % of the box points.
    thinned = object_dropout(sample, np.random.default_rng(1), SensorNoise(object_dropout=1.0,
                                                                           object_thinning=(0.4, 0.4)))
    dropped = 1 - points_in_boxes(thinned.points, boxes).sum() / member.sum()
    assert 0.4 < dropped < 0.4 + 1 / 6 + 0.1  # 40 % thinned, plus one pyramid of the rest
