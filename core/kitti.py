"""The KITTI object format: calibration, ``label_2`` records, camera <-> LiDAR boxes, FOV crop, difficulty.

Camera boxes are KITTI's ``(x, y, z, l, h, w, ry)`` with ``(x, y, z)`` the bottom centre in the rectified
camera frame (x right, y down, z forward). LiDAR boxes are ``[x, y, z, l, w, h, yaw]`` with z at the centre,
in the Velodyne frame (x forward, y left, z up). ``yaw = -ry - pi / 2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cloud_formats.raw_bin import read_bin

__all__ = ["Calibration", "KittiObject", "read_labels", "write_labels", "labels_text", "format_label",
           "camera_to_lidar_boxes", "lidar_to_camera_boxes", "fov_mask", "difficulty", "boxes_2d_from_lidar",
           "read_points", "IMAGE_SIZE", "MIN_HEIGHT", "MAX_OCCLUSION", "MAX_TRUNCATION"]

IMAGE_SIZE = (1242, 375)  # (width, height) of image_2 for the 2011_09_26 recordings
# The devkit's limits per level (Easy, Moderate, Hard): an object counts at a level when its 2D box is taller than
# MIN_HEIGHT px and its occlusion and truncation are at most MAX_OCCLUSION and MAX_TRUNCATION.
MIN_HEIGHT = (40, 25, 25)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)


@dataclass(frozen=True)
class Calibration:
    """``P2 [3, 4]``, ``R0_rect [3, 3]``, ``Tr_velo_to_cam [3, 4]`` of one frame."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    @classmethod
    def from_file(cls, path: str | Path) -> "Calibration":
        return cls.from_text(Path(path).read_text(), str(path))

    @classmethod
    def from_text(cls, text: str, source: str = "calib") -> "Calibration":
        values: dict[str, np.ndarray] = {}
        for line in text.splitlines():
            if ":" not in line:
                continue
            key, data = line.split(":", 1)
            numbers = data.split()
            if numbers:
                try:
                    values[key.strip()] = np.array([float(v) for v in numbers], dtype=np.float64)
                except ValueError:
                    raise ValueError(f"{source}: {key.strip()} holds non-numbers") from None
        try:
            return cls(values["P2"].reshape(3, 4), values["R0_rect"].reshape(3, 3),
                       values["Tr_velo_to_cam"].reshape(3, 4))
        except KeyError as missing:
            raise ValueError(f"{source}: calibration lacks {missing}") from None

    def to_text(self) -> str:
        """The calib file: P0..P3 (P0, P1, P3 repeat P2's intrinsics without baseline), R0_rect, Tr_velo_to_cam,
        Tr_imu_to_velo (identity: not used)."""
        p = " ".join(f"{v:.12e}" for v in self.P2.ravel())
        lines = [f"P{i}: {p}" for i in range(4)]
        lines.append("R0_rect: " + " ".join(f"{v:.12e}" for v in self.R0_rect.ravel()))
        lines.append("Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in self.Tr_velo_to_cam.ravel()))
        lines.append("Tr_imu_to_velo: " + " ".join(f"{v:.12e}" for v in np.eye(3, 4).ravel()))
        return "\n".join(lines) + "\n"

    @property
    def velo_to_rect(self) -> np.ndarray:
        """4x4 transform from LiDAR to the rectified camera frame."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    def lidar_to_rect(self, xyz: np.ndarray) -> np.ndarray:
        xyz = np.asarray(xyz, dtype=np.float64)
        return xyz @ self.velo_to_rect[:3, :3].T + self.velo_to_rect[:3, 3]

    def rect_to_lidar(self, xyz: np.ndarray) -> np.ndarray:
        inverse = np.linalg.inv(self.velo_to_rect)
        return np.asarray(xyz, dtype=np.float64) @ inverse[:3, :3].T + inverse[:3, 3]

    def rect_to_image(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``[N, 2]`` and depth ``[N]`` of rectified-camera points."""
        homogeneous = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1) @ self.P2.T
        depth = homogeneous[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = homogeneous[:, :2] / depth[:, None]
        return pixels, depth


@dataclass
class KittiObject:
    """One line of a ``label_2`` file (``score`` only in prediction files)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: np.ndarray  # [4]: left, top, right, bottom (px)
    dimensions: np.ndarray  # [3]: h, w, l (m)
    location: np.ndarray  # [3]: x, y, z of the bottom centre, rectified camera frame
    rotation_y: float
    score: float | None = None

    @property
    def camera_box(self) -> np.ndarray:
        """``[x, y, z, l, h, w, ry]``."""
        h, w, l = self.dimensions
        return np.array([*self.location, l, h, w, self.rotation_y], dtype=np.float64)

    @property
    def height_px(self) -> float:
        return float(self.bbox[3] - self.bbox[1])


def read_labels(path: str | Path) -> list[KittiObject]:
    objects = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (15, 16):
            raise ValueError(f"{path}:{number}: a KITTI label has 15 fields (16 with a score), got {len(fields)}")
        v = [float(x) for x in fields[1:]]
        objects.append(KittiObject(fields[0], v[0], int(v[1]), v[2], np.array(v[3:7]), np.array(v[7:10]),
                                   np.array(v[10:13]), v[13], v[14] if len(v) == 15 else None))
    return objects


def format_label(obj: KittiObject) -> str:
    h, w, l = obj.dimensions
    text = (f"{obj.type} {obj.truncated:.2f} {int(obj.occluded)} {obj.alpha:.2f} "
            f"{obj.bbox[0]:.2f} {obj.bbox[1]:.2f} {obj.bbox[2]:.2f} {obj.bbox[3]:.2f} "
            f"{h:.2f} {w:.2f} {l:.2f} {obj.location[0]:.2f} {obj.location[1]:.2f} {obj.location[2]:.2f} "
            f"{obj.rotation_y:.2f}")
    return text if obj.score is None else f"{text} {obj.score:.4f}"


def labels_text(objects: list[KittiObject]) -> str:
    """The ``label_2`` file of ``objects``: one line each (with the score when there is one)."""
    return "".join(format_label(o) + "\n" for o in objects)


def write_labels(path: str | Path, objects: list[KittiObject]) -> None:
    Path(path).write_text(labels_text(objects))


def camera_to_lidar_boxes(camera: np.ndarray, calib: Calibration) -> np.ndarray:
    """``[N, 7]`` camera boxes ``(x, y, z, l, h, w, ry)`` -> LiDAR boxes ``(x, y, z, l, w, h, yaw)``."""
    camera = np.asarray(camera, dtype=np.float64).reshape(-1, 7)
    xyz = calib.rect_to_lidar(camera[:, :3])
    l, h, w, ry = camera[:, 3], camera[:, 4], camera[:, 5], camera[:, 6]
    xyz[:, 2] += h / 2  # bottom centre -> centre
    return np.stack([xyz[:, 0], xyz[:, 1], xyz[:, 2], l, w, h, -ry - math.pi / 2], axis=1)


def lidar_to_camera_boxes(lidar: np.ndarray, calib: Calibration) -> np.ndarray:
    """Inverse of :func:`camera_to_lidar_boxes`."""
    lidar = np.asarray(lidar, dtype=np.float64).reshape(-1, 7)
    bottom = lidar[:, :3].copy()
    bottom[:, 2] -= lidar[:, 5] / 2
    xyz = calib.lidar_to_rect(bottom)
    ry = -lidar[:, 6] - math.pi / 2
    ry = (ry + math.pi) % (2 * math.pi) - math.pi
    return np.stack([xyz[:, 0], xyz[:, 1], xyz[:, 2], lidar[:, 3], lidar[:, 5], lidar[:, 4], ry], axis=1)


def _lidar_box_corners(lidar: np.ndarray) -> np.ndarray:
    """``[N, 8, 3]`` corners of LiDAR boxes."""
    x, y, z, l, w, h, yaw = (lidar[:, i] for i in range(7))
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    lx, ly, lz = l[:, None] * sx, w[:, None] * sy, h[:, None] * sz
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([lx * cos - ly * sin + x[:, None], lx * sin + ly * cos + y[:, None], lz + z[:, None]], -1)


def boxes_2d_from_lidar(lidar: np.ndarray, calib: Calibration,
                        image_size: tuple[int, int] = IMAGE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Image boxes ``[N, 4]`` (clipped to the image) of LiDAR boxes, and their truncation ``[N]`` (share of the
    unclipped box outside the image). Boxes behind the camera get truncation 1."""
    lidar = np.asarray(lidar, dtype=np.float64).reshape(-1, 7)
    if len(lidar) == 0:
        return np.zeros((0, 4)), np.zeros(0)
    corners = _lidar_box_corners(lidar).reshape(-1, 3)
    pixels, depth = calib.rect_to_image(calib.lidar_to_rect(corners))
    pixels, depth = pixels.reshape(-1, 8, 2), depth.reshape(-1, 8)
    front = np.all(depth > 0.1, axis=1)
    pixels = np.where(front[:, None, None], pixels, 0.0)
    full = np.concatenate([pixels.min(axis=1), pixels.max(axis=1)], axis=1)
    width, height = image_size
    clipped = np.stack([np.clip(full[:, 0], 0, width - 1), np.clip(full[:, 1], 0, height - 1),
                        np.clip(full[:, 2], 0, width - 1), np.clip(full[:, 3], 0, height - 1)], axis=1)
    area_full = np.maximum(full[:, 2] - full[:, 0], 1e-9) * np.maximum(full[:, 3] - full[:, 1], 1e-9)
    area_clipped = np.clip(clipped[:, 2] - clipped[:, 0], 0, None) * np.clip(clipped[:, 3] - clipped[:, 1], 0, None)
    truncation = np.where(front, 1.0 - area_clipped / area_full, 1.0)
    return clipped, np.clip(truncation, 0.0, 1.0)


def fov_mask(points: np.ndarray, calib: Calibration, image_size: tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """Points that project inside image 2 (in front of the camera): KITTI's "velodyne_reduced" crop."""
    pixels, depth = calib.rect_to_image(calib.lidar_to_rect(points[:, :3]))
    width, height = image_size
    with np.errstate(invalid="ignore"):
        return (depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & \
            (pixels[:, 1] < height)


def difficulty(obj: KittiObject) -> int:
    """0 Easy, 1 Moderate, 2 Hard: the easiest level at which the evaluation counts ``obj``
    (:mod:`tadp.core.evaluation`); -1 if none."""
    for level in range(3):
        if (obj.height_px > MIN_HEIGHT[level] and obj.occluded <= MAX_OCCLUSION[level]
                and obj.truncated <= MAX_TRUNCATION[level]):
            return level
    return -1


def read_points(path: str | Path) -> np.ndarray:
    """A KITTI velodyne ``.bin``: ``[N, 4]`` float32 (x, y, z, reflectance)."""
    return read_bin(Path(path).read_bytes())


def ground_truth_boxes(label_path: str | Path, calib: Calibration) -> tuple[np.ndarray, list[str]]:
    """The labelled objects of a ``label_2`` file as LiDAR boxes: ``(boxes [N, 7] x, y, z, l, w, h, yaw,
    their types)``; ``DontCare`` regions are left out (they are not objects)."""
    objects = [o for o in read_labels(label_path) if o.type != "DontCare"]
    boxes = camera_to_lidar_boxes(np.array([o.camera_box for o in objects]).reshape(-1, 7), calib)
    return boxes, [o.type for o in objects]
