"""What the ONNX file says about itself (``metadata_props`` written by ``tadp export``)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from tadp.core.precision import canonical_precision

from tadp.core.pipeline import PostProcessing, with_recorded_choices

__all__ = ["ModelMetadata"]


@dataclass(frozen=True)
class ModelMetadata:
    preset: str
    class_names: tuple[str, ...]
    point_range: tuple[float, ...]
    voxel_size: tuple[float, ...]
    score_threshold: float
    nms_iou: float
    max_detections: int
    pre_nms_top_k: int
    weights: str
    checkpoint_sha256: str
    versions: dict
    config: dict
    raw: dict
    operating_threshold: dict | None = None  # {"value", "chosen_on", ...} when tadp export chose one
    precision: str = "f32"  # of the file's arithmetic: f32, or int8 (QDQ) from tadp export --precision int8
    calibration: dict | None = None  # int8 only: the calibration set and method
    point_columns: tuple[str, ...] = ("x", "y", "z", "reflectance")  # what the graph reads per point, in order
    nms_groups: tuple[tuple[int, ...], ...] | None = None  # labels suppressed together (CenterPoint's heads)
    # {"slope", "offset", ...} when tadp calibrate fitted a score map: the runtime reports calibrated scores
    score_calibration: dict | None = None

    @property
    def columns(self) -> int:
        return len(self.point_columns)

    @property
    def box_size(self) -> int:
        """Values per box: 7 (x, y, z, l, w, h, yaw), or 9 with the velocity vx, vy (a head that predicts it)."""
        return 9 if "vel" in self.config.get("head", {}).get("head_order", ()) else 7

    @property
    def post(self) -> PostProcessing:
        """The runtime's post-processing; with a score calibration, every score and threshold on its scale (the
        graph's own threshold mapped through it)."""
        return with_recorded_choices(self.raw_post, self.raw)

    @property
    def raw_post(self) -> PostProcessing:
        """The post-processing on the graph's own scores (no calibration, the graph's threshold)."""
        return PostProcessing(self.class_names, self.score_threshold, self.nms_iou, self.max_detections,
                              self.nms_groups)

    @classmethod
    def from_props(cls, props: dict[str, str]) -> "ModelMetadata":
        missing = [k for k in ("tadp.preset", "tadp.config", "tadp.class_names", "tadp.nms") if k not in props]
        if missing:
            raise ValueError(f"not a tadp export: metadata lacks {missing}")
        nms = json.loads(props["tadp.nms"])
        return cls(
            preset=props["tadp.preset"],
            class_names=tuple(json.loads(props["tadp.class_names"])),
            point_range=tuple(json.loads(props["tadp.point_range"])),
            voxel_size=tuple(json.loads(props["tadp.voxel_size"])),
            score_threshold=float(nms["score_threshold"]),
            nms_iou=float(nms["iou"]),
            max_detections=int(nms["max_detections"]),
            pre_nms_top_k=int(nms["pre_nms_top_k"]),
            weights=props.get("tadp.weights", ""),
            checkpoint_sha256=props.get("tadp.checkpoint_sha256", ""),
            versions=json.loads(props.get("tadp.versions", "{}")),
            config=json.loads(props["tadp.config"]),
            raw=dict(props),
            operating_threshold=(json.loads(props["tadp.operating_threshold"])
                                 if "tadp.operating_threshold" in props else None),
            precision=canonical_precision(props.get("tadp.precision", "f32")),
            calibration=json.loads(props["tadp.calibration"]) if "tadp.calibration" in props else None,
            point_columns=tuple(json.loads(props.get("tadp.point_columns", '["x", "y", "z", "reflectance"]'))),
            nms_groups=(tuple(tuple(g) for g in nms["groups"]) if nms.get("groups") is not None else None),
            score_calibration=(json.loads(props["tadp.score_calibration"])
                               if "tadp.score_calibration" in props else None),
        )
