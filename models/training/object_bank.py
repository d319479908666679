"""A bank of real labelled objects, pasted into other scans as a 64-beam sensor would have seen them there.

SECOND's ground-truth sampling pastes an object at the place it was cut from. This bank moves it, and keeps the
scan physical while doing so:

* **Moves that keep the visible faces**: a rotation about the sensor's vertical axis, a mirror in the vertical
  plane through the sensor and the object's centre, and a shift outwards along the ray through its centre. Each
  leaves the angle under which the sensor sees the object unchanged, so the faces that carry points stay the
  faces that face the sensor.
* **Range thinning** (:func:`rescan`): a shifted object is sampled again on the sensor's angular grid (its 64 beam
  elevations, :data:`AZIMUTH_STEP` in azimuth), one return per cell, the nearest. An object moved from r to r'
  keeps about (r / r')^2 of its points, in rings, as the sensor would return them.
* **On the local ground** (:func:`local_ground`): the box bottom is set to the ground under the new place,
  measured from the scene's own points; a place without visible ground, one whose "ground" lies far above or
  below the object's own (a hedge top, a roof), or one with an obstacle inside the box, is refused.
* **No overlap**: no bird's-eye overlap with any box of the scene (ignored ones included) or pasted before.
* **Occlusion** (:func:`occlude`): a scene point behind a pasted object's return along the same ray (sensor
  cell) is removed, and so is an object point behind a nearer scene return. A labelled box of the scene that
  loses its points this way is ignored rather than taught.

Cars are pasted as labels; pedestrians and cyclists (or any other class) as unlabelled points: hard negatives of
real appearance. Everything is in the sensor frame, boxes ``(x, y, z, l, w, h, yaw)`` with z the box centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.geometry import bev_overlap
from tadp.core.kitti import Calibration, ground_truth_boxes, read_points

from .dataset import Sample
from .sensor_augment import beam_index, points_in_boxes
from .synth import ELEVATIONS

__all__ = ["BankObject", "ObjectBank", "PasteConfig", "AZIMUTH_STEP", "sensor_cells", "rescan", "occlude",
           "local_ground", "rotate_about_sensor", "mirror_about_ray", "shift_along_ray"]

# KITTI's HDL-64E at 10 Hz returns about 2,000 points per ring over the full turn.
AZIMUTH_STEP = math.radians(0.18)


@dataclass
class BankObject:
    """One labelled object. ``box [7]``, ``points [n, 4]`` (x, y, z, reflectance) inside it, in the sensor frame
    of the frame ``frame`` it came from; ``name`` its KITTI class."""

    name: str
    frame: str
    box: np.ndarray
    points: np.ndarray


@dataclass(frozen=True)
class PasteConfig:
    """What :meth:`ObjectBank.paste` draws. The defaults are what training uses."""

    cars: int = 3  # pasted car labels per frame (at most; places that fail every rule are skipped)
    negatives: int = 2  # pasted objects of other classes (unlabelled)
    rotation: float = math.radians(25.0)  # about the sensor, uniform in +-
    mirror: float = 0.5  # chance of the mirror in the plane through the sensor and the object
    shift: float = 0.5  # chance of a shift outwards along the ray
    max_range_factor: float = 1.6  # the shift moves the centre from r to at most this times r
    max_range: float = 60.0
    intensity: tuple[float, float] = (0.8, 1.2)  # reflectance scale
    half_fov: float = math.radians(38.0)  # centres stay within the camera's view, where KITTI labels objects
    crop_fov: float = math.radians(41.0)  # pasted points beyond it are dropped, as the scene's FOV crop drops them
    tries: int = 8  # places drawn per object before it is given up
    max_lift: float = 0.5  # the ground under the new place at most this far above or below the old one
    min_points: int = 5  # an object with fewer points left after the move and the occlusion is not pasted


def _azimuth(xy: np.ndarray) -> np.ndarray:
    return np.arctan2(xy[..., 1], xy[..., 0])


def sensor_cells(points: np.ndarray, elevations: np.ndarray = ELEVATIONS,
                 azimuth_step: float = AZIMUTH_STEP) -> np.ndarray:
    """``points [N, >=3]`` -> ``[N]`` int64 id of the sensor cell (nearest beam elevation x azimuth bin) each lies
    on: two points with the same id lie on one laser ray."""
    beams = beam_index(points, elevations).astype(np.int64)
    bins = np.floor((_azimuth(points) + math.pi) / azimuth_step).astype(np.int64)
    return bins * len(elevations) + beams


def _ranges(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points[:, :3].astype(np.float64), axis=1)


def _nearest_rows(cells: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Index of the nearest point of each cell, cells in ascending order."""
    order = np.lexsort((ranges, cells))
    first = np.ones(len(order), bool)
    first[1:] = cells[order][1:] != cells[order][:-1]
    return order[first]


def _nearest_per_cell(cells: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique cells, the smallest range in each)."""
    rows = _nearest_rows(cells, ranges)
    return cells[rows], ranges[rows]


def rescan(points: np.ndarray, shrink: float = 1.0, elevations: np.ndarray = ELEVATIONS,
           azimuth_step: float = AZIMUTH_STEP) -> np.ndarray:
    """``[N]`` bool: the points a sensor ray returns: per sensor cell (:func:`sensor_cells`) the nearest point, and
    only where the cell's centre ray passes within ``shrink`` half-cells of it in elevation and azimuth.

    Points sampled on the sensor's grid and moved outwards from r to r' (``shrink = r / r'``) lie on a grid
    ``shrink`` times finer; a cell returns one of them only where its centre ray hits the object's surface,
    as the sensor's fixed grid would scan the object at its new range. ``shrink = 1`` keeps the nearest point
    of every cell."""
    if len(points) == 0:
        return np.zeros(0, bool)
    cells = sensor_cells(points, elevations, azimuth_step)
    ranges = _ranges(points)
    candidate = np.ones(len(points), bool)
    if shrink < 1.0:
        beams = len(elevations)
        azimuth = _azimuth(points)
        centre_azimuth = ((cells // beams) + 0.5) * azimuth_step - math.pi
        elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
        ranked = np.sort(elevations)
        gaps = np.diff(ranked)
        beam = cells % beams
        position = np.searchsorted(ranked, elevations[beam]).clip(0, len(ranked) - 1)
        spacing = gaps[np.clip(position - (elevation < elevations[beam]), 0, len(gaps) - 1)]
        candidate = ((np.abs(azimuth - centre_azimuth) <= shrink * azimuth_step / 2)
                     & (np.abs(elevation - elevations[beam]) <= shrink * spacing / 2))
    rows = np.flatnonzero(candidate)
    keep = np.zeros(len(points), bool)
    keep[rows[_nearest_rows(cells[rows], ranges[rows])]] = True
    return keep


def occlude(scene: np.ndarray, pasted: np.ndarray, margin: float = 0.3, elevations: np.ndarray = ELEVATIONS,
            azimuth_step: float = AZIMUTH_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Which points survive when ``pasted [M, >=3]`` is put into ``scene [N, >=3]``: ``(keep_scene [N],
    keep_pasted [M])``. A scene point is hidden when a pasted point on its cell or on an azimuth neighbour (the
    sampling of two scans never lines up exactly) is more than ``margin`` metres nearer; a pasted point is hidden
    when a scene point on its own cell is more than ``margin`` nearer."""
    keep_scene = np.ones(len(scene), bool)
    keep_pasted = np.ones(len(pasted), bool)
    if len(scene) == 0 or len(pasted) == 0:
        return keep_scene, keep_pasted
    beams = len(elevations)
    scene_cells, scene_ranges = sensor_cells(scene, elevations, azimuth_step), _ranges(scene)
    pasted_cells, pasted_ranges = sensor_cells(pasted, elevations, azimuth_step), _ranges(pasted)
    # The pasted object's nearest range per cell, spread to the azimuth neighbours (+-1 bin, same beam).
    cells, nearest = _nearest_per_cell(pasted_cells, pasted_ranges)
    spread = np.concatenate([cells - beams, cells, cells + beams])
    cells, nearest = _nearest_per_cell(spread, np.tile(nearest, 3))
    at = np.searchsorted(cells, scene_cells).clip(0, len(cells) - 1)
    hit = cells[at] == scene_cells
    keep_scene[hit] = scene_ranges[hit] <= nearest[at[hit]] + margin
    cells, nearest = _nearest_per_cell(scene_cells, scene_ranges)
    at = np.searchsorted(cells, pasted_cells).clip(0, len(cells) - 1)
    hit = cells[at] == pasted_cells
    keep_pasted[hit] = pasted_ranges[hit] <= nearest[at[hit]] + margin
    return keep_scene, keep_pasted


def local_ground(scene: np.ndarray, xy: np.ndarray, radius: float = 4.0, min_points: int = 10,
                 percentile: float = 10.0) -> float | None:
    """The ground height under ``xy [2]``: the ``percentile`` of the z of scene points within ``radius`` metres
    in bird's-eye view; None where fewer than ``min_points`` are there (no ground in sight)."""
    near = np.hypot(scene[:, 0] - xy[0], scene[:, 1] - xy[1]) <= radius
    if near.sum() < min_points:
        return None
    return float(np.percentile(scene[near, 2], percentile))


def rotate_about_sensor(box: np.ndarray, points: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Box and points turned by ``angle`` (radians) about the sensor's vertical axis."""
    c, s = math.cos(angle), math.sin(angle)
    rotation = np.array([[c, -s], [s, c]])
    box, points = box.copy(), points.copy()
    box[:2] = rotation @ box[:2]
    box[6] += angle
    points[:, :2] = points[:, :2] @ rotation.T
    return box, points


def mirror_about_ray(box: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box and points mirrored in the vertical plane through the sensor and the box centre."""
    phi = math.atan2(box[1], box[0])
    c, s = math.cos(2 * phi), math.sin(2 * phi)
    reflection = np.array([[c, s], [s, -c]])
    box, points = box.copy(), points.copy()
    box[:2] = reflection @ box[:2]
    box[6] = 2 * phi - box[6]
    points[:, :2] = points[:, :2] @ reflection.T
    return box, points


def shift_along_ray(box: np.ndarray, points: np.ndarray, new_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Box and points translated in bird's-eye view along the ray through the box centre, to ``new_range`` metres
    (BEV) from the sensor, then :func:`rescan`-thinned if the move was outwards (the points are taken to be
    sampled on the sensor's grid where they are, as a real scan's are)."""
    old_range = math.hypot(box[0], box[1])
    offset = (new_range / old_range - 1.0) * box[:2]
    box, points = box.copy(), points.copy()
    box[:2] += offset
    points[:, :2] += offset
    if new_range > old_range:
        points = points[rescan(points, shrink=old_range / new_range)]
    return box, points


class ObjectBank:
    """Real labelled objects to paste (see the module docstring for the rules).

    Args:
        objects: the bank. car_class: the class pasted as a label; every other class is pasted unlabelled.
    """

    def __init__(self, objects: list[BankObject], car_class: str = "Car"):
        self.objects = objects
        self.car_class = car_class
        self.cars = [o for o in objects if o.name == car_class]
        self.negatives = [o for o in objects if o.name != car_class]

    def __len__(self) -> int:
        return len(self.objects)

    @classmethod
    def from_kitti(cls, root: str | Path, frames: list[str] | None = None, classes=("Car", "Pedestrian", "Cyclist"),
                   min_points: int = 10, car_class: str = "Car") -> "ObjectBank":
        """Every object of ``classes`` in the KITTI-format folder ``root`` (``frames`` of it) with at least
        ``min_points`` points inside its box, cut from the whole sweep."""
        root = Path(root)
        frames = frames if frames is not None else sorted(p.stem for p in (root / "velodyne").glob("*.bin"))
        objects = []
        for frame in frames:
            calib = Calibration.from_file(root / "calib" / f"{frame}.txt")
            boxes, names = ground_truth_boxes(root / "label_2" / f"{frame}.txt", calib)
            points = read_points(root / "velodyne" / f"{frame}.bin")
            wanted = [i for i, name in enumerate(names) if name in classes]
            for i, inside in zip(wanted, points_in_boxes(points, boxes[wanted])):
                if inside.sum() >= min_points:
                    objects.append(BankObject(names[i], frame, boxes[i].astype(np.float64), points[inside].copy()))
        return cls(objects, car_class)

    def summary(self) -> dict:
        """Objects per class and the frames they came from."""
        counts: dict[str, int] = {}
        for o in self.objects:
            counts[o.name] = counts.get(o.name, 0) + 1
        return {"objects": counts, "frames": sorted({o.frame for o in self.objects})}

    def _moved(self, obj: BankObject, rng: np.random.Generator, config: PasteConfig):
        box, points = obj.box, obj.points.astype(np.float64)
        if rng.random() < config.mirror:
            box, points = mirror_about_ray(box, points)
        box, points = rotate_about_sensor(box, points, rng.uniform(-config.rotation, config.rotation))
        if rng.random() < config.shift:
            here = math.hypot(box[0], box[1])
            farthest = min(here * config.max_range_factor, config.max_range)
            if farthest > here:
                box, points = shift_along_ray(box, points, rng.uniform(here, farthest))
        points = points[np.abs(_azimuth(points)) <= config.crop_fov].copy()
        points[:, 3] = np.clip(points[:, 3] * rng.uniform(*config.intensity), 0.0, 0.99)
        return box, points

    def _placed(self, obj: BankObject, scene: np.ndarray, occupied: np.ndarray, rng: np.random.Generator,
                config: PasteConfig):
        """A moved copy of ``obj`` that passes the rules against ``scene`` and ``occupied``, or None."""
        for _ in range(config.tries):
            box, points = self._moved(obj, rng, config)
            if len(points) < config.min_points or abs(math.atan2(box[1], box[0])) > config.half_fov or box[0] <= 0:
                continue
            if len(occupied) and bev_overlap(box[None], occupied.astype(np.float64)).max() > 0:
                continue
            ground = local_ground(scene, box[:2])
            if ground is None:
                continue
            lift = ground + box[5] / 2 - box[2]
            if abs(lift) > config.max_lift:  # not a road: a hedge top, a roof, a ditch
                continue
            box = box.copy()
            box[2] += lift
            points = points.copy()
            points[:, 2] += lift
            # The box above the ground (from the lower of the old and new bottoms, so a low obstacle taken for
            # ground still counts): whatever is left inside it is an obstacle.
            bottom = min(box[2], box[2] - lift) - box[5] / 2 + 0.15
            top = box[2] + box[5] / 2
            body = box.copy()
            body[2], body[5] = (bottom + top) / 2, top - bottom
            if points_in_boxes(scene, body[None])[0].sum() > 3:
                continue
            return box, points
        return None

    def paste(self, sample: Sample, rng: np.random.Generator, config: PasteConfig = PasteConfig()) -> Sample:
        """``sample`` with up to ``config.cars`` bank cars (labelled) and ``config.negatives`` other objects
        (unlabelled) pasted under the module's rules."""
        drawn = []
        if self.cars and config.cars:
            drawn += [(self.cars[i], True) for i in rng.integers(0, len(self.cars), config.cars)]
        if self.negatives and config.negatives:
            drawn += [(self.negatives[i], False) for i in rng.integers(0, len(self.negatives), config.negatives)]
        if not drawn:
            return sample
        scene = sample.points
        occupied = np.concatenate([sample.gt_boxes, sample.ignore_boxes]).reshape(-1, 7).astype(np.float64)
        pasted_boxes, pasted_points, labelled = [], [], []
        for obj, is_car in drawn:
            placed = self._placed(obj, scene, occupied, rng, config)
            if placed is None:
                continue
            box, points = placed
            occupied = np.concatenate([occupied, box[None]])
            pasted_boxes.append(box)
            pasted_points.append(points)
            labelled.append(is_car)
        if not pasted_boxes:
            return sample
        boxes = np.array(pasted_boxes)
        grown = boxes.copy()
        grown[:, 3:6] += 0.2
        inside = points_in_boxes(scene, grown)
        owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(pasted_points)])
        objects = np.concatenate(pasted_points)
        # What of each object the sensor would still see: not behind a nearer scene return, and (the pasted
        # objects hide each other too) the nearest return of each cell among them.
        _, keep_objects = occlude(scene[~inside.any(axis=0)], objects)
        keep_objects &= rescan(objects)
        survivors = np.bincount(owner[keep_objects], minlength=len(boxes)) >= config.min_points
        if not survivors.any():
            return sample
        # Only the objects that stay are cut into the scene and cast shadows: one that failed leaves no trace.
        objects = objects[keep_objects & survivors[owner]]
        scene = scene[~inside[survivors].any(axis=0)]
        keep_scene, _ = occlude(scene, objects)
        new_scene = scene[keep_scene]
        gt, ignore = sample.gt_boxes, sample.ignore_boxes
        if len(gt):  # a scene box the pasted objects emptied is no longer something to learn
            before = points_in_boxes(sample.points, gt).sum(axis=1)
            after = points_in_boxes(new_scene, gt).sum(axis=1)
            emptied = (after < config.min_points) & (before >= config.min_points)
            ignore = np.concatenate([ignore, gt[emptied]]).reshape(-1, 7)
            gt, gt_labels = gt[~emptied], sample.gt_labels[~emptied]
        else:
            gt_labels = sample.gt_labels
        cars = boxes[survivors & np.array(labelled)]
        points = np.concatenate([new_scene, objects.astype(np.float32)]).astype(np.float32)
        return Sample(sample.frame, points, np.concatenate([gt, cars]).astype(np.float32).reshape(-1, 7),
                      np.concatenate([gt_labels, np.zeros(len(cars), np.int64)]),
                      ignore.astype(np.float32).reshape(-1, 7))
