"""The real object bank's rules (occlusion, range thinning, placement on the ground, moves that keep the visible
faces) against hand-made scans: a small ray caster puts boxes and a ground plane on the sensor's own angular grid,
so each rule is checked against what the sensor would have returned for the same scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tadp.core.geometry import bev_overlap
from tadp.models.training.dataset import KittiDataset, Sample
from tadp.models.training.object_bank import (AZIMUTH_STEP, BankObject, ObjectBank, PasteConfig, local_ground,
                                              mirror_about_ray, occlude, rescan, rotate_about_sensor, sensor_cells,
                                              shift_along_ray)
from tadp.models.training.sensor_augment import points_in_boxes
from tadp.models.training.synth import ELEVATIONS

GROUND = -1.73


def _cast(boxes: list[np.ndarray], ground: bool = True, half_width: float = math.radians(30)) -> tuple:
    """Every ray of the sensor grid (beams x azimuth bin centres within +-half_width) against axis-aligned boxes
    ``(x, y, z, l, w, h, 0)`` and the ground plane: ``(points [N, 4], hit [N])``, ``hit`` the index of the box
    each return came from, -1 for the ground."""
    azimuths = (np.arange(-half_width, half_width, AZIMUTH_STEP) // AZIMUTH_STEP + 0.5) * AZIMUTH_STEP
    el, az = np.meshgrid(ELEVATIONS, azimuths, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    owner = np.full(len(d), -2)
    if ground:
        t = np.where(d[:, 2] < 0, GROUND / np.minimum(d[:, 2], -1e-9), np.inf)
        t[t > 120] = np.inf
        best, owner = t, np.where(np.isfinite(t), -1, -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, box in enumerate(boxes):
            lo, hi = box[:3] - box[3:6] / 2, box[:3] + box[3:6] / 2
            t1, t2 = (lo - 0) / d, (hi - 0) / d
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (near <= far) & (near > 0) & (near < best)
            best[hit], owner[hit] = near[hit], k
    keep = owner > -2
    xyz = d[keep] * best[keep, None]
    return np.concatenate([xyz, np.full((len(xyz), 1), 0.3)], 1).astype(np.float32), owner[keep]


def _grown(box: np.ndarray, by: float = 1e-3) -> np.ndarray:
    """The box a millimetre larger: ray-cast points lie on its faces, and float32 rounds either way."""
    return np.concatenate([box[:3], box[3:6] + by, box[6:]])


def _car(x: float, y: float, l: float = 4.0, w: float = 1.8, h: float = 1.5) -> np.ndarray:
    return np.array([x, y, GROUND + h / 2, l, w, h, 0.0])


def test_rescan_keeps_the_nearest_return_of_each_ray():
    direction = np.array([math.cos(-0.1), 0.0, math.sin(-0.1)])
    points = np.array([[*(direction * 12), 0.1], [*(direction * 10), 0.2], [0.0, 10.0, -1.0, 0.3]])
    np.testing.assert_array_equal(rescan(points), [False, True, True])
    assert rescan(np.zeros((0, 4))).shape == (0,)


def test_sensor_cells_separate_neighbouring_rays():
    points, _ = _cast([_car(10, 0)], ground=False)
    assert len(np.unique(sensor_cells(points))) == len(points)  # one ray, one cell


@pytest.mark.parametrize("near, far, side", [(8.0, 16.0, 0.0), (10.0, 25.0, 2.0), (12.0, 18.0, 2.4),
                                             (15.0, 40.0, 3.0), (20.0, 30.0, 0.0)])
def test_shift_outwards_thins_to_what_the_sensor_returns_there(near, far, side):
    box = _car(near, side)
    points, _ = _cast([box], ground=False)
    moved_box, moved = shift_along_ray(box, points, far * math.hypot(near, side) / near)
    np.testing.assert_allclose(moved_box[:2], [far, side * far / near], atol=1e-9)
    direct, _ = _cast([moved_box], ground=False)
    # The same car scanned at the far place has as many returns, within a quarter: a shift keeps the angle
    # under which the sides are seen, not the one of the roof, whose sampling changes with elevation.
    assert 0.75 * len(direct) <= len(moved) <= 1.15 * len(direct)
    assert len(moved) < len(points) * (near / far) ** 1.5
    assert points_in_boxes(moved, _grown(moved_box)[None])[0].all()


def test_shift_inwards_keeps_every_point():
    box = _car(20.0, 3.0)
    points, _ = _cast([box], ground=False)
    _, moved = shift_along_ray(box, points, 15.0)
    assert len(moved) == len(points)


def test_occlusion_matches_a_scan_of_the_combined_scene():
    wall = np.array([25.0, 0.0, GROUND + 2.0, 0.5, 12.0, 4.0, 0.0])
    car = _car(12.0, 0.5)
    scene, _ = _cast([wall])
    pasted, _ = _cast([car], ground=False)
    keep_scene, keep_pasted = occlude(scene, pasted)
    direct, owner = _cast([wall, car])
    # Scene returns that survive: those the combined scan still has from the wall and the ground (the +-1 bin
    # spread of the shadow may take a column more per side).
    expected_scene = int((owner != 1).sum())
    assert expected_scene - 2 * 64 <= keep_scene.sum() <= expected_scene
    assert keep_pasted.all()  # nothing of the scene stands in front of the car
    hidden = scene[~keep_scene]
    # Only what lies behind the car's near face is removed: the wall, and the ground under and beyond the car.
    assert (hidden[:, 0] >= car[0] - car[3] / 2).all()
    assert ((hidden[:, 0] > 24.0) | (hidden[:, 2] < GROUND + 0.01)).all()


def test_occlusion_hides_the_pasted_object_behind_a_nearer_scene_object():
    pole = np.array([6.0, 0.0, GROUND + 2.0, 0.3, 0.3, 4.0, 0.0])
    car = _car(15.0, 0.0)
    scene, _ = _cast([pole], ground=False)
    pasted, _ = _cast([car], ground=False)
    keep_scene, keep_pasted = occlude(scene, pasted)
    assert keep_scene.all()
    direct, owner = _cast([pole, car], ground=False)
    assert abs(int(keep_pasted.sum()) - int((owner == 1).sum())) <= 2
    assert 0 < keep_pasted.sum() < len(pasted)


@pytest.mark.parametrize("seed", range(5))
def test_rotation_and_mirror_keep_the_viewing_angle_and_the_points_inside(seed):
    rng = np.random.default_rng(seed)
    box = np.array([rng.uniform(5, 40), rng.uniform(-15, 15), -0.9, 4.0, 1.7, 1.5, rng.uniform(-3, 3)])
    local = rng.uniform(-0.5, 0.5, (50, 3)) * box[3:6]
    c, s = math.cos(box[6]), math.sin(box[6])
    xyz = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1) + box[:3]
    points = np.concatenate([xyz, rng.uniform(0, 1, (50, 1))], 1)

    def viewing(b):  # the box's heading against the ray through its centre
        return (b[6] - math.atan2(b[1], b[0]) + math.pi) % (2 * math.pi) - math.pi

    for moved_box, moved in (rotate_about_sensor(box, points, rng.uniform(-1, 1)), mirror_about_ray(box, points)):
        assert points_in_boxes(moved, _grown(moved_box)[None])[0].all()
        np.testing.assert_allclose(np.linalg.norm(moved[:, :3], axis=1), np.linalg.norm(points[:, :3], axis=1))
    turned, _ = rotate_about_sensor(box, points, 0.7)
    assert math.isclose(viewing(turned), viewing(box), abs_tol=1e-9)
    mirrored, mirrored_points = mirror_about_ray(box, points)
    assert math.isclose(viewing(mirrored), -viewing(box), abs_tol=1e-9)
    np.testing.assert_allclose(mirrored[:3], box[:3], atol=1e-9)  # the centre lies on the mirror
    np.testing.assert_allclose(mirror_about_ray(mirrored, mirrored_points)[1], points, atol=1e-9)


def test_local_ground_reads_the_ground_under_clutter():
    scene, _ = _cast([np.array([15.0, 2.0, GROUND + 1.0, 0.4, 0.4, 2.0, 0.0])])
    assert local_ground(scene, np.array([15.0, 1.0])) == pytest.approx(GROUND, abs=0.01)
    assert local_ground(scene, np.array([15.0, -40.0])) is None  # outside the scan: no ground in sight


def _bank_car(x: float, y: float, h: float = 1.5) -> BankObject:
    box = _car(x, y, h=h)
    points, _ = _cast([box], ground=False)
    return BankObject("Car", "bank", box, points)


def _bank_pedestrian(x: float, y: float) -> BankObject:
    box = np.array([x, y, GROUND + 0.85, 0.6, 0.6, 1.7, 0.0])
    points, _ = _cast([box], ground=False)
    return BankObject("Pedestrian", "bank", box, points)


def _scene(boxes: list[np.ndarray], labelled: list[np.ndarray]) -> Sample:
    points, _ = _cast(boxes)
    gt = np.array(labelled, np.float32).reshape(-1, 7)
    return Sample("scene", points, gt, np.zeros(len(gt), np.int64), np.zeros((0, 7), np.float32))


@pytest.mark.parametrize("seed", range(6))
def test_paste_places_cars_on_the_ground_apart_and_labels_only_cars(seed):
    parked = _car(14.0, -4.0)
    sample = _scene([parked], [parked])
    bank = ObjectBank([_bank_car(9.0, 2.5), _bank_car(18.0, 4.0), _bank_pedestrian(11.0, -1.0)])
    config = PasteConfig(cars=3, negatives=2, half_fov=math.radians(28))
    out = bank.paste(sample, np.random.default_rng(seed), config)
    new = out.gt_boxes[1:]
    assert len(new) >= 1 and (out.gt_labels == 0).all()
    np.testing.assert_allclose(out.gt_boxes[0], parked, atol=1e-5)
    overlap = bev_overlap(out.gt_boxes.astype(np.float64), out.gt_boxes.astype(np.float64))
    np.fill_diagonal(overlap, 0)
    assert overlap.max() == 0
    np.testing.assert_allclose(new[:, 2] - new[:, 5] / 2, GROUND, atol=0.05)  # bottoms on the ground
    counts = points_in_boxes(out.points, new).sum(axis=1)
    assert (counts >= config.min_points).all()
    assert np.abs(np.arctan2(new[:, 1], new[:, 0])).max() <= config.half_fov + 1e-6
    # Every extra return of the scene beyond the pasted cars' belongs to a pasted pedestrian (unlabelled) or is
    # none: the scene itself never gains points.
    outside = ~points_in_boxes(out.points, new).any(axis=0)
    assert outside.sum() <= len(sample.points) + 2 * len(bank.negatives[0].points)


@pytest.mark.parametrize("hedge_height", [1.2, 0.4])
def test_paste_refuses_a_place_with_an_obstacle_inside(hedge_height):
    # A tall hedge hides the ground (the car would stand on its top: refused by the ground rule); a low one
    # leaves ground in sight, and the car's box would hold the hedge (refused by the obstacle rule).
    hedge = np.array([10.0, 0.0, GROUND + hedge_height / 2, 6.0, 6.0, hedge_height, 0.0])
    sample = _scene([hedge], [])
    bank = ObjectBank([_bank_car(10.0, 0.0)])
    config = PasteConfig(cars=1, negatives=0, rotation=0.0, mirror=0.0, shift=0.0)
    out = bank.paste(sample, np.random.default_rng(0), config)
    assert len(out.gt_boxes) == 0 and len(out.points) == len(sample.points)


@pytest.mark.parametrize("height, hidden", [(2.2, True), (1.5, False)])
def test_a_scene_car_hidden_by_a_pasted_one_is_ignored_not_taught(height, hidden):
    far = _car(30.0, 0.0)
    sample = _scene([far], [far])
    bank = ObjectBank([_bank_car(10.0, 0.0, h=height)])
    config = PasteConfig(cars=1, negatives=0, rotation=0.0, mirror=0.0, shift=0.0)
    out = bank.paste(sample, np.random.default_rng(0), config)
    # A 2.2 m tall car 10 m away hides a car at 30 m; the sensor, 1.73 m up, sees that one's roof over a 1.5 m one.
    if hidden:
        np.testing.assert_allclose(out.gt_boxes, [bank.cars[0].box], atol=1e-5)
        np.testing.assert_allclose(out.ignore_boxes, [far], atol=1e-5)
    else:
        np.testing.assert_allclose(out.gt_boxes, [far, bank.cars[0].box], atol=1e-5)
        assert len(out.ignore_boxes) == 0


def test_an_object_hidden_from_the_sensor_leaves_no_trace():
    # A 2 m wide wall 6 m away hides the bank car's place at 10 m, while the ground beside the place stays in
    # sight: the place passes every rule but visibility, the car is not pasted, and the scene loses no point to
    # its box or its shadow.
    wall = np.array([6.0, 0.0, GROUND + 2.0, 0.4, 2.0, 4.0, 0.0])
    sample = _scene([wall], [])
    config = PasteConfig(cars=1, negatives=0, rotation=0.0, mirror=0.0, shift=0.0)
    bank = ObjectBank([_bank_car(10.0, 0.0)])
    assert bank._placed(bank.cars[0], sample.points, np.zeros((0, 7)), np.random.default_rng(0), config) is not None
    assert bank.paste(sample, np.random.default_rng(0), config) is sample


def test_no_pasting_leaves_the_sample_as_it_is():
    sample = _scene([], [])
    assert ObjectBank([]).paste(sample, np.random.default_rng(0)) is sample
    config = PasteConfig(cars=0, negatives=0)
    assert ObjectBank([_bank_car(10.0, 0.0)]).paste(sample, np.random.default_rng(0), config) is sample


def test_bank_of_the_real_adaptation_frames(adapt_dir):
    bank = ObjectBank.from_kitti(adapt_dir)
    summary = bank.summary()
    # 17 cars in all; the one with 3 points in its box is below the bank's 10-point floor.
    assert summary["objects"]["Car"] == 16
    assert summary["objects"]["Pedestrian"] + summary["objects"]["Cyclist"] >= 20
    for obj in bank.objects:
        assert points_in_boxes(obj.points, _grown(obj.box)[None])[0].all()
    real = KittiDataset(adapt_dir, ["000142"])[0]
    out = bank.paste(real, np.random.default_rng(0), PasteConfig(cars=3, negatives=2))
    assert len(out.gt_boxes) > len(real.gt_boxes)
    assert bev_overlap(out.gt_boxes[len(real.gt_boxes):].astype(np.float64),
                       real.gt_boxes.astype(np.float64)).max() == 0
