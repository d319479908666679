"""LiDAR-frame detections to KITTI label records (camera frame, 2D box from projecting the 3D box)."""

from __future__ import annotations

import math
import numpy as np

from .kitti import Calibration, KittiObject, boxes_2d_from_lidar, lidar_to_camera_boxes

__all__ = ["lidar_predictions_to_objects"]


def lidar_predictions_to_objects(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, class_names,
                                 calib: Calibration) -> list[KittiObject]:
    """Detections ``[M, 7]`` (LiDAR frame) -> KITTI objects with a score; boxes behind the camera are dropped.
    ``class_names`` maps a label index to its name (a sequence or a dict)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(boxes) == 0:
        return []
    camera = lidar_to_camera_boxes(boxes, calib)
    boxes_2d, truncation = boxes_2d_from_lidar(boxes, calib)
    objects = []
    for i in range(len(boxes)):
        if truncation[i] >= 1.0:
            continue
        x, y, z, l, h, w, ry = camera[i]
        alpha = (ry - math.atan2(x, z) + math.pi) % (2 * math.pi) - math.pi
        objects.append(KittiObject(class_names[int(labels[i])], 0.0, 0, alpha, boxes_2d[i], np.array([h, w, l]),
                                   np.array([x, y, z]), float(ry), float(scores[i])))
    return objects
