"""Augmentations that make a model trained on generated scans hold up on real sensors.

* :class:`ObjectDatabase`: ground-truth sampling as SECOND does it: cars (their box and the points inside it) cut
  from other training frames and pasted at their own place, where they collide with nothing; the scene's points
  inside a pasted box are removed first, so nothing floats through it.
* :func:`sensor_noise`: beam dropout (a 64-beam scan thinned to its even or odd 32 beams), random point dropout,
  reflectance scaled and jittered (sensors and materials differ in calibration).
* :func:`object_dropout`: SE-SSD's shape-aware augmentation in its dropout and sparsify parts (Zheng et al.,
  CVPR 2021): a labelled object's points thinned, and the points of one of its six face pyramids removed, so
  that a model does not learn that a car is a complete, dense shell (real cars return fewer points than
  generated ones at every range up to 40 m: ``tadp scan-stats``).

All take and return :class:`~tadp.models.training.dataset.Sample` in the sensor frame, before the global flip /
rotation / scaling of :func:`~tadp.models.training.dataset.augment`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tadp.core.geometry import bev_overlap

from .dataset import KittiDataset, Sample

__all__ = ["SensorNoise", "ObjectDatabase", "sensor_noise", "object_dropout", "face_pyramid", "points_in_boxes",
           "beam_index"]


@dataclass(frozen=True)
class SensorNoise:
    """Probabilities and ranges of :func:`sensor_noise` (the defaults are what training uses)."""

    beam_dropout: float = 0.2  # chance that a frame keeps every other beam only
    point_dropout: tuple[float, float] = (0.0, 0.15)  # share of points dropped, uniform in this range
    reflectance_scale: tuple[float, float] = (0.8, 1.2)
    reflectance_noise: float = 0.03  # standard deviation, added after scaling, then clipped to [0, 1)
    # object_dropout: chance per labelled object that its points are thinned (a share uniform in
    # object_thinning dropped) and the points of one of its six face pyramids (chosen uniformly) removed.
    object_dropout: float = 0.0
    object_thinning: tuple[float, float] = (0.0, 0.5)


def beam_index(points: np.ndarray, elevations: np.ndarray) -> np.ndarray:
    """``points [N, >=3]`` (sensor frame) -> index ``[N]`` of the nearest laser elevation in ``elevations [B]``
    (radians, any order)."""
    elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    order = np.argsort(elevations)
    ranked = elevations[order]
    right = np.clip(np.searchsorted(ranked, elevation), 1, len(ranked) - 1)
    nearer_left = (elevation - ranked[right - 1]) < (ranked[right] - elevation)
    return order[np.where(nearer_left, right - 1, right)]


def sensor_noise(sample: Sample, rng: np.random.Generator, noise: SensorNoise = SensorNoise(),
                 elevations: np.ndarray | None = None) -> Sample:
    """Beam dropout (when ``elevations`` gives the sensor's lasers), point dropout and reflectance jitter."""
    points = sample.points
    keep = np.ones(len(points), bool)
    if elevations is not None and rng.random() < noise.beam_dropout:
        keep &= beam_index(points, elevations) % 2 == rng.integers(0, 2)
    keep &= rng.random(len(points)) >= rng.uniform(*noise.point_dropout)
    points = points[keep].copy()
    scaled = points[:, 3] * rng.uniform(*noise.reflectance_scale) + rng.normal(0, noise.reflectance_noise,
                                                                                len(points))
    points[:, 3] = np.clip(scaled, 0.0, 0.99)
    return Sample(sample.frame, points, sample.gt_boxes, sample.gt_labels, sample.ignore_boxes)


def face_pyramid(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """``[N]`` index 0-5 of the face pyramid of ``box [7]`` (x, y, z, l, w, h, yaw) each point lies in: the
    pyramids have the box centre as apex and a face as base (0 / 1: front / back end, 2 / 3: left / right side,
    4 / 5: top / bottom), i.e. the axis where the point's coordinate relative to the half-size is largest."""
    along, across, up = (axis[0] for axis in box_frame(points, box[None]))
    scaled = np.stack([along / (box[3] / 2), across / (box[4] / 2), up / (box[5] / 2)])  # [3, N]
    axis = np.argmax(np.abs(scaled), axis=0)
    negative = np.take_along_axis(scaled, axis[None], 0)[0] < 0
    return 2 * axis + negative


def object_dropout(sample: Sample, rng: np.random.Generator, noise: SensorNoise) -> Sample:
    """Each labelled box (``gt_boxes``), with probability ``noise.object_dropout``: a share uniform in
    ``noise.object_thinning`` of its points dropped, and every point of one face pyramid
    (:func:`face_pyramid`) removed. Points outside the chosen boxes and all labels are unchanged."""
    if noise.object_dropout <= 0 or len(sample.gt_boxes) == 0 or len(sample.points) == 0:
        return sample
    chosen = np.flatnonzero(rng.random(len(sample.gt_boxes)) < noise.object_dropout)
    if len(chosen) == 0:
        return sample
    points = sample.points
    keep = np.ones(len(points), bool)
    inside = points_in_boxes(points, sample.gt_boxes[chosen])
    for box, mask in zip(sample.gt_boxes[chosen], inside):
        rows = np.flatnonzero(mask)
        thinned = rng.random(len(rows)) < rng.uniform(*noise.object_thinning)
        emptied = face_pyramid(points[rows], box) == rng.integers(0, 6)
        keep[rows[thinned | emptied]] = False
    return Sample(sample.frame, points[keep], sample.gt_boxes, sample.gt_labels, sample.ignore_boxes)


def box_frame(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[N, >=3]`` points in the frames of ``[B, 7]`` boxes (x, y, z, l, w, h, yaw): ``(along, across, up)``,
    each ``[B, N]`` float64, from the box centre along its heading, to its left, and up."""
    d = points[None, :, :3].astype(np.float64) - boxes[:, None, :3]
    c, s = np.cos(-boxes[:, 6])[:, None], np.sin(-boxes[:, 6])[:, None]
    return d[..., 0] * c - d[..., 1] * s, d[..., 0] * s + d[..., 1] * c, d[..., 2]


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``[N, >=3]`` points, ``[B, 7]`` boxes (x, y, z, l, w, h, yaw) -> ``[B, N]`` bool: point inside box."""
    if len(boxes) == 0:
        return np.zeros((0, len(points)), bool)
    u, v, w = box_frame(points, boxes)
    return ((np.abs(u) <= boxes[:, 3:4] / 2) & (np.abs(v) <= boxes[:, 4:5] / 2)
            & (np.abs(w) <= boxes[:, 5:6] / 2))


class ObjectDatabase:
    """Labelled objects of a training set, to paste into other frames (SECOND's ground-truth sampling).

    Args:
        boxes (ndarray[K, 7]): x, y, z, l, w, h, yaw in the sensor frame of the frame each came from.
        labels (ndarray[K]): class index.
        points (list[ndarray[n_k, 4]]): the points inside each box.
        min_points: objects with fewer points are never pasted (they teach nothing and look like noise).
    """

    def __init__(self, boxes: np.ndarray, labels: np.ndarray, points: list[np.ndarray], min_points: int = 5):
        keep = np.array([len(p) >= min_points for p in points], bool)
        self.boxes = boxes[keep].astype(np.float32).reshape(-1, 7)
        self.labels = labels[keep]
        self.points = [p for p, k in zip(points, keep) if k]

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def from_dataset(cls, dataset: KittiDataset, progress: bool = False, **kwargs) -> "ObjectDatabase":
        """Every learnable object of ``dataset`` (the rated classes; ignored ones are never pasted)."""
        boxes, labels, points = [], [], []
        indices = range(len(dataset))
        if progress:
            from tqdm import tqdm

            indices = tqdm(indices, desc="object database", unit="frame")
        for i in indices:
            sample = dataset[i]
            inside = points_in_boxes(sample.points, sample.gt_boxes)
            for box, label, mask in zip(sample.gt_boxes, sample.gt_labels, inside):
                boxes.append(box)
                labels.append(label)
                points.append(sample.points[mask])
        return cls(np.array(boxes, np.float32).reshape(-1, 7), np.array(labels, np.int64), points, **kwargs)

    def paste(self, sample: Sample, rng: np.random.Generator, target: int = 15, max_tries: int = 30) -> Sample:
        """Paste objects until ``sample`` holds ``target`` learnable boxes (or ``max_tries`` candidates were
        drawn). A candidate is kept only where its box overlaps (in bird's-eye view) no box of the frame,
        ignored boxes included, and no box pasted before it."""
        wanted = target - len(sample.gt_boxes)
        if wanted <= 0 or len(self) == 0:
            return sample
        occupied = np.concatenate([sample.gt_boxes, sample.ignore_boxes]).reshape(-1, 7)
        chosen: list[int] = []
        for index in rng.choice(len(self), size=min(max_tries, len(self)), replace=False):
            if len(chosen) == wanted:
                break
            candidate = self.boxes[index:index + 1]
            if len(occupied) and bev_overlap(candidate.astype(np.float64), occupied.astype(np.float64)).max() > 0:
                continue
            chosen.append(int(index))
            occupied = np.concatenate([occupied, candidate])
        if not chosen:
            return sample
        boxes = self.boxes[chosen]
        # Clear the scene inside each pasted box (slightly enlarged), then put the object's points there.
        grown = boxes.copy()
        grown[:, 3:6] += 0.2
        scene = sample.points[~points_in_boxes(sample.points, grown).any(axis=0)]
        points = np.concatenate([scene] + [self.points[i] for i in chosen]).astype(np.float32)
        return Sample(sample.frame, points, np.concatenate([sample.gt_boxes, boxes]).astype(np.float32),
                      np.concatenate([sample.gt_labels, self.labels[chosen]]), sample.ignore_boxes)

