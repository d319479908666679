"""How a folder of scans looks to a detector: the statistics on which synthetic and real LiDAR frames are compared.

``tadp scan-stats DIR [DIR ...]`` prints them side by side. Each is computed the same way on every folder (the
camera field of view only, as KITTI labels it), so a gap between two columns is a gap between the scans, not between
two definitions:

* points per car against range (median count inside the labelled box, per 10 m band),
* the reflectance histogram (share of points per tenth of [0, 1]),
* the share of ground points (within 0.2 m of the lowest point of their 2 m x 2 m cell, that cell at most 1 m
  above the lowest ground expected under a 1.73 m sensor),
* car bottoms above the local ground (box bottom minus the lowest non-car point within 4 m of its centre),
* occlusion levels and truncation of the labelled cars, cars and points per frame,
* the shape of a car's points (cars 5-45 m away with at least 30 points inside their box; per car, then the
  median over cars): the share above 0.6 and below 0.3 of the box height, the share darker than 0.05 and brighter
  than 0.5, and how far the points more than 0.25 m above the box bottom lie inside the box's nearest side or end.

The real frames are measured, never trained on: this is how the generator is checked against them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tadp.core.kitti import Calibration, camera_to_lidar_boxes, fov_mask, read_labels, read_points

from .sensor_augment import box_frame, points_in_boxes

__all__ = ["ScanStats", "scan_stats", "car_shape", "format_comparison", "RANGE_BANDS"]

RANGE_BANDS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 70.0)
GROUND_CELL = 2.0
GROUND_BAND = 0.2
SHAPE_RANGE = (5.0, 45.0)
SHAPE_MIN_POINTS = 30


@dataclass
class ScanStats:
    """Statistics of one folder (see the module docstring for each definition)."""

    root: str
    frames: int = 0
    points_per_frame: list[int] = field(default_factory=list)
    cars_per_frame: list[int] = field(default_factory=list)
    car_points: dict[str, list[int]] = field(default_factory=dict)  # range band -> point counts
    reflectance_hist: np.ndarray = field(default_factory=lambda: np.zeros(10))
    ground_share: list[float] = field(default_factory=list)
    car_bottom_above_ground: list[float] = field(default_factory=list)
    occlusion: np.ndarray = field(default_factory=lambda: np.zeros(4))
    truncated_share: list[float] = field(default_factory=list)
    car_shape: dict[str, list[float]] = field(default_factory=lambda: {key: [] for key in _SHAPE_ROWS})

    def summary(self) -> dict[str, str]:
        """Row name -> formatted value, in a fixed order."""
        rows = {"frames": str(self.frames),
                "FOV points per frame (median)": _median(self.points_per_frame, "{:.0f}"),
                "cars per frame (mean)": _mean(self.cars_per_frame, "{:.1f}")}
        for band, counts in self.car_points.items():
            rows[f"points per car, {band} m (median, n)"] = (_median(counts, "{:.0f}") + f" ({len(counts)})")
        hist = self.reflectance_hist / max(self.reflectance_hist.sum(), 1)
        rows["reflectance mean"] = f"{float((hist * (np.arange(10) + 0.5) / 10).sum()):.3f}"
        rows["reflectance share 0-0.1 / 0.1-0.3 / 0.3-0.5 / >0.5"] = " / ".join(
            f"{v:.2f}" for v in (hist[0], hist[1:3].sum(), hist[3:5].sum(), hist[5:].sum()))
        rows["ground share (mean)"] = _mean(self.ground_share, "{:.2f}")
        rows["car bottom above ground, m (median)"] = _median(self.car_bottom_above_ground, "{:+.2f}")
        occ = self.occlusion / max(self.occlusion.sum(), 1)
        rows["car occlusion 0/1/2/3"] = " / ".join(f"{v:.2f}" for v in occ)
        rows["cars truncated > 0.1 (share)"] = _mean(self.truncated_share, "{:.2f}")
        for key, row in _SHAPE_ROWS.items():
            values = self.car_shape[key]
            rows[row] = _median(values, "{:.2f}") + f" ({len(values)})"
        return rows


_SHAPE_ROWS = {"upper": "car points above 0.6 of its height (median share, n cars)",
               "lower": "car points below 0.3 of its height (median share, n cars)",
               "dark": "car points with reflectance < 0.05 (median share, n cars)",
               "bright": "car points with reflectance > 0.5 (median share, n cars)",
               "bottom": "car points within 0.1 m of the box bottom (median share, n cars)",
               "inset": "car body points' distance inside the nearest side or end, m (median, n cars)"}


def car_shape(points: np.ndarray, box: np.ndarray) -> dict[str, float] | None:
    """The shape statistics of one car: ``points [N, 4]`` (x, y, z, reflectance) inside its LiDAR box
    ``box [7]`` (x, y, z, l, w, h, yaw). None when the car is outside 5-45 m or holds fewer than 30 points;
    ``inset`` is left out when no point lies 0.25 m above the box bottom."""
    if not SHAPE_RANGE[0] < float(np.hypot(box[0], box[1])) < SHAPE_RANGE[1] or len(points) < SHAPE_MIN_POINTS:
        return None
    along, across, up = (axis[0] for axis in box_frame(points, box[None]))
    height = (up + box[5] / 2) / box[5]
    inset = np.minimum(box[3] / 2 - np.abs(along), box[4] / 2 - np.abs(across))[height * box[5] > 0.25]
    shape = {"upper": float(np.mean(height > 0.6)), "lower": float(np.mean(height < 0.3)),
             "dark": float(np.mean(points[:, 3] < 0.05)), "bright": float(np.mean(points[:, 3] > 0.5)),
             "bottom": float(np.mean(height * box[5] < 0.1))}
    return shape | ({"inset": float(np.median(inset))} if len(inset) else {})


def _median(values, fmt: str) -> str:
    return fmt.format(float(np.median(values))) if len(values) else "-"


def _mean(values, fmt: str) -> str:
    return fmt.format(float(np.mean(values))) if len(values) else "-"


def _ground_mask(points: np.ndarray) -> np.ndarray:
    cells = np.floor(points[:, :2] / GROUND_CELL).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    lowest = np.full(inverse.max() + 1 if len(inverse) else 0, np.inf)
    np.minimum.at(lowest, inverse, points[:, 2])
    cell_low = lowest[inverse]
    return (points[:, 2] - cell_low < GROUND_BAND) & (cell_low < -1.73 + 1.0)


def scan_stats(root: str | Path, frames: list[str] | None = None, classes=("Car",)) -> ScanStats:
    """Statistics of the KITTI-format folder ``root`` (``velodyne/``, ``label_2/``, ``calib/``)."""
    root = Path(root)
    names = frames if frames is not None else sorted(p.stem for p in (root / "velodyne").glob("*.bin"))
    if not names:
        raise FileNotFoundError(f"no velodyne/*.bin under {root}")
    bands = [f"{int(lo)}-{int(hi)}" for lo, hi in zip(RANGE_BANDS[:-1], RANGE_BANDS[1:])]
    stats = ScanStats(str(root), car_points={band: [] for band in bands})
    for name in names:
        calib = Calibration.from_file(root / "calib" / f"{name}.txt")
        points = read_points(root / "velodyne" / f"{name}.bin")
        points = points[fov_mask(points, calib)]
        labels = [o for o in read_labels(root / "label_2" / f"{name}.txt") if o.type in classes]
        stats.frames += 1
        stats.points_per_frame.append(len(points))
        stats.cars_per_frame.append(len(labels))
        stats.reflectance_hist += np.histogram(np.clip(points[:, 3], 0, 0.999), bins=10, range=(0, 1))[0]
        ground = _ground_mask(points)
        stats.ground_share.append(float(ground.mean()) if len(points) else 0.0)
        if not labels:
            continue
        boxes = camera_to_lidar_boxes(np.array([o.camera_box for o in labels]), calib)
        inside = points_in_boxes(points, boxes)  # [cars, N]
        on_car = inside.any(axis=0)
        for obj, box, mask in zip(labels, boxes, inside):
            distance = float(np.hypot(box[0], box[1]))
            band = np.searchsorted(RANGE_BANDS, distance, side="right") - 1
            if 0 <= band < len(bands):
                stats.car_points[bands[band]].append(int(mask.sum()))
            near = (~on_car) & (np.hypot(points[:, 0] - box[0], points[:, 1] - box[1]) < 4.0)
            if near.any():
                stats.car_bottom_above_ground.append(float(box[2] - box[5] / 2 - points[near, 2].min()))
            if 0 <= obj.occluded <= 3:
                stats.occlusion[obj.occluded] += 1
            stats.truncated_share.append(float(obj.truncated > 0.1))
            shape = car_shape(points[mask], box)
            if shape is not None:
                for key, value in shape.items():
                    stats.car_shape[key].append(value)
    return stats


def format_comparison(columns: list[ScanStats]) -> str:
    """A Markdown table, one column per folder."""
    summaries = [c.summary() for c in columns]
    rows = list(summaries[0])
    header = "| statistic | " + " | ".join(Path(c.root).as_posix() for c in columns) + " |"
    lines = [header, "|---|" + "---|" * len(columns)]
    for row in rows:
        lines.append(f"| {row} | " + " | ".join(s.get(row, "-") for s in summaries) + " |")
    return "\n".join(lines)
