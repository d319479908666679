"""KITTI-format frames for training: points (FOV-cropped), boxes to learn, boxes to ignore; augmentation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.kitti import Calibration, camera_to_lidar_boxes, difficulty, fov_mask, read_labels, read_points

__all__ = ["Sample", "KittiDataset", "augment"]


@dataclass
class Sample:
    """One frame. ``gt_boxes [G, 7]`` (LiDAR frame, x, y, z, l, w, h, yaw) are the classes to learn;
    ``ignore_boxes [I, 7]`` are similar classes (Van for Car) and DontCare regions with a 3-D box, whose anchors
    count as neither positive nor negative."""

    frame: str
    points: np.ndarray
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    ignore_boxes: np.ndarray


class KittiDataset:
    """Frames of a KITTI-format folder (``velodyne/``, ``label_2/``, ``calib/``), real or from ``tadp synth``.

    Args:
        root: the folder. frames: frame ids to use (default: every velodyne file).
        classes: the classes to learn, in label order. similar: per class, the classes ignored rather than
            counted as background (the paper's "similar classes": Van for Car).
        fov_only: keep only points that project into image 2, as KITTI's labels cover only that view.
        rated_only: the paper's rule (Sec. IV-A): objects outside the easy, moderate and hard levels (too small,
            too occluded or too truncated) are not learned; their anchors are ignored rather than taught as
            background, as for similar classes.
    """

    def __init__(self, root: str | Path, frames: list[str] | None = None, classes=("Car",),
                 similar={"Car": ("Van",)}, fov_only: bool = True, rated_only: bool = True):
        self.root = Path(root)
        self.frames = frames if frames is not None else sorted(p.stem for p in (self.root / "velodyne").glob("*.bin"))
        if not self.frames:
            raise FileNotFoundError(f"no velodyne/*.bin under {self.root}")
        self.classes = tuple(classes)
        self.ignored = {name for c in self.classes for name in similar.get(c, ())} | {"DontCare"}
        self.fov_only = fov_only
        self.rated_only = rated_only

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Sample:
        frame = self.frames[index]
        calib = Calibration.from_file(self.root / "calib" / f"{frame}.txt")
        points = read_points(self.root / "velodyne" / f"{frame}.bin")
        if self.fov_only:
            points = points[fov_mask(points, calib)]
        labels = read_labels(self.root / "label_2" / f"{frame}.txt") if (self.root / "label_2").exists() else []
        ours = [o for o in labels if o.type in self.classes]
        learn = [o for o in ours if not self.rated_only or difficulty(o) >= 0]
        unrated = [o for o in ours if self.rated_only and difficulty(o) < 0]
        # DontCare carries a 3-D box only in synthetic data; KITTI's has the -1000 placeholder.
        ignore = [o for o in labels if o.type in self.ignored and o.location[0] > -999] + unrated
        gt = camera_to_lidar_boxes(np.array([o.camera_box for o in learn]).reshape(-1, 7), calib)
        ig = camera_to_lidar_boxes(np.array([o.camera_box for o in ignore]).reshape(-1, 7), calib)
        gt_labels = np.array([self.classes.index(o.type) for o in learn], dtype=np.int64)
        return Sample(frame, points, gt.astype(np.float32), gt_labels, ig.astype(np.float32))


def _rotate_z(xyz: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = xyz.copy()
    out[:, 0] = xyz[:, 0] * c - xyz[:, 1] * s
    out[:, 1] = xyz[:, 0] * s + xyz[:, 1] * c
    return out


def augment(sample: Sample, rng: np.random.Generator, rotation: float = math.pi / 4,
            scale: tuple[float, float] = (0.95, 1.05), flip: bool = True, shuffle: bool = True) -> Sample:
    """Global flip across the x axis, rotation about z in ``[-rotation, rotation]`` and scaling, applied alike
    to points and boxes. ``shuffle`` permutes the points (seeded by ``rng``): the training voxel cap keeps the
    first-born voxels, so without it a frame would always lose the same tail of its scan order."""
    points = sample.points[rng.permutation(len(sample.points))] if shuffle else sample.points.copy()
    boxes = [sample.gt_boxes.copy(), sample.ignore_boxes.copy()]
    if flip and rng.random() < 0.5:
        points[:, 1] = -points[:, 1]
        for b in boxes:
            b[:, 1] = -b[:, 1]
            b[:, 6] = -b[:, 6]
    angle = rng.uniform(-rotation, rotation)
    points[:, :3] = _rotate_z(points[:, :3], angle)
    factor = rng.uniform(*scale)
    points[:, :3] *= factor
    for b in boxes:
        b[:, :3] = _rotate_z(b[:, :3], angle)
        b[:, 6] += angle
        b[:, :6] *= factor
    return Sample(sample.frame, points, boxes[0], sample.gt_labels.copy(), boxes[1])
