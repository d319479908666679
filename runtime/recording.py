"""Rerun recordings (``.rrd``) of clouds and their detections, with ``rerun-sdk`` (``pip install 'tadp[rerun]'``).

Entities: ``lidar/points`` (coloured by height or by reflectance), ``lidar/detections`` (``Boxes3D`` labelled
with class and score, coloured by class) and, when labels are given, ``lidar/ground_truth`` (white). One step
of the ``frame`` timeline per cloud, and the message time on ``sensor_time`` where there is one (bags)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tadp.core.pictures import CLASS_COLOURS, GROUND_TRUTH_COLOUR, point_colours

__all__ = ["RerunRecording", "POINTS_ENTITY", "DETECTIONS_ENTITY", "GROUND_TRUTH_ENTITY"]

POINTS_ENTITY = "lidar/points"
DETECTIONS_ENTITY = "lidar/detections"
GROUND_TRUTH_ENTITY = "lidar/ground_truth"


def _boxes3d(rr, boxes: np.ndarray, labels: list[str], colours: np.ndarray):
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    half_yaw = boxes[:, 6] / 2.0
    quaternions = np.stack([np.zeros_like(half_yaw), np.zeros_like(half_yaw), np.sin(half_yaw),
                            np.cos(half_yaw)], axis=1)  # about z, xyzw
    return rr.Boxes3D(centers=boxes[:, :3], half_sizes=boxes[:, 3:6] / 2.0,
                      quaternions=[rr.Quaternion(xyzw=q) for q in quaternions], labels=labels,
                      colors=np.asarray(colours, dtype=np.uint8).reshape(-1, 3))


class RerunRecording:
    """One ``.rrd`` file written frame by frame; ``colour_by``: ``height`` or ``intensity``."""

    def __init__(self, path: str | Path, colour_by: str = "height", application: str = "tadp"):
        try:
            import rerun as rr
        except ImportError as error:
            raise ImportError(f"Rerun recordings need rerun-sdk: pip install 'tadp[rerun]' ({error})") from None
        if colour_by not in ("height", "intensity"):
            raise ValueError(f"colour_by is height or intensity, not {colour_by!r}")
        self.rr, self.path, self.colour_by = rr, Path(path), colour_by
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(application)
        self.stream.save(str(self.path))
        self.stream.log("lidar", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.frames = 0

    def log_frame(self, points: np.ndarray, boxes: list[dict], ground_truth: tuple[np.ndarray, list[str]] | None = None,
                  sequence: int | None = None, time_ns: int | None = None) -> None:
        """One cloud (``points [N, >= 4]``), its ``boxes`` (the JSON box schema) and optionally its labelled
        boxes (``[M, 7]`` and their types) at ``sequence`` (default: the next frame) and ``time_ns``."""
        rr, stream = self.rr, self.stream
        stream.set_time("frame", sequence=self.frames if sequence is None else sequence)
        if time_ns is not None:
            stream.set_time("sensor_time", timestamp=np.datetime64(int(time_ns), "ns"))
        points = np.asarray(points, dtype=np.float32)
        stream.log(POINTS_ENTITY, rr.Points3D(points[:, :3], colors=point_colours(points, self.colour_by),
                                              radii=0.03))
        array = np.array([[b["x"], b["y"], b["z"], b["l"], b["w"], b["h"], b["yaw"]] for b in boxes],
                         dtype=np.float64).reshape(-1, 7)
        colours = [CLASS_COLOURS[min(int(b.get("class_index", 0)), len(CLASS_COLOURS) - 1)] for b in boxes]
        stream.log(DETECTIONS_ENTITY, _boxes3d(rr, array, [f"{b['label']} {b['score']:.2f}" for b in boxes],
                                               np.array(colours).reshape(-1, 3)))
        if ground_truth is not None:
            gt_boxes, gt_types = ground_truth
            stream.log(GROUND_TRUTH_ENTITY, _boxes3d(rr, gt_boxes, list(gt_types),
                                                     np.tile(GROUND_TRUTH_COLOUR, (len(gt_types), 1))))
        self.frames += 1

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()

    def __enter__(self) -> "RerunRecording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
