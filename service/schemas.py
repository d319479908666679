"""Request and response schemas of the HTTP API."""

from __future__ import annotations

from pydantic import BaseModel, Field

from tadp.core.pipeline import BOX_SCHEMA

__all__ = ["BoxOut", "ModelRef", "Timing", "DetectResponse", "ErrorBody", "ErrorResponse", "ModelInfo", "Health"]


class BoxOut(BaseModel):
    """A detection in the LiDAR frame (x forward, y left, z up): centre and size in metres, yaw in radians.
    The reference of the one box schema (``tadp.core.pipeline.BOX_SCHEMA``) that ``tadp detect`` and
    ``tadp detect-batch`` write too."""

    x: float
    y: float
    z: float
    l: float
    w: float
    h: float
    yaw: float
    score: float
    label: str = Field(description="the class name")
    vx: float | None = Field(None, description="velocity along x, m/s (models that predict it, e.g. CenterPoint "
                                                "on nuScenes)")
    vy: float | None = Field(None, description="velocity along y, m/s")


class ModelRef(BaseModel):
    name: str
    version: str
    sha256: str


class Timing(BaseModel):
    decode: float = Field(description="body decoding, ms")
    inference: float = Field(description="onnxruntime, ms")
    nms: float = Field(description="rotated NMS, ms")


class DetectResponse(BaseModel):
    box_schema: int = Field(BOX_SCHEMA, description="the version of the boxes' fields")
    boxes: list[BoxOut]
    num_points: int = Field(description="points received")
    num_points_dropped: int = Field(description="points with a NaN or infinite value, dropped")
    model: ModelRef
    timing_ms: Timing
    kitti_labels: str | None = Field(None, description="KITTI label_2 lines, when a calibration was sent")
    points: list[list[float]] | None = Field(
        None, description="with return_points=N: up to N of the decoded points, [x, y, z, intensity] each "
                          "(every k-th, in the cloud's order), for a viewer to draw")


class ErrorBody(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class ModelInfo(BaseModel):
    name: str
    sha256: str
    runtime: str = Field(description="onnxruntime or openvino")
    precision: str = Field(description="the runtime's floating-point arithmetic: f32 or bf16")
    file_precision: str = Field(description="the file's arithmetic: f32, or int8 (QDQ)")
    operating_threshold: float | None = Field(
        None, description="the score threshold a request that names none gets (chosen on a held-out split)")
    metadata: dict[str, str]


class Health(BaseModel):
    status: str
