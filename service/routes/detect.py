"""``POST /detect``: one point cloud in, boxes out. The accepted bodies are those of
:data:`tadp.core.cloud_formats.FORMATS`, plus a multipart form with a file field and an optional calibration."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool

from tadp.core import cloud_formats
from tadp.core.cloud_formats import MAX_POINT_DIM, DecodeLimits
from tadp.core.kitti import Calibration
from tadp.runtime.detector import Detector

from ..body import MULTIPART, read_cloud_request
from ..deps import AppState, get_detector, get_state, require_api_key
from ..errors import ApiError
from ..schemas import DetectResponse, ErrorResponse

router = APIRouter(dependencies=[Depends(require_api_key)])

ERRORS = (400, 401, 408, 413, 415, 422, 503)
MAX_RETURNED_POINTS = 200_000


def request_body_doc() -> dict:
    """The OpenAPI request body, one entry per registered format. An empty body is a cloud of 0 points."""
    binary = {"type": "string", "format": "binary"}
    content = {fmt.media_types[0]: {"schema": binary, "description": fmt.doc} for fmt in cloud_formats.FORMATS}
    content[MULTIPART] = {"schema": {"type": "object", "properties": {
        "file": {**binary, "description": ", ".join(cloud_formats.suffixes()) + " file (format from its name)"},
        "calib": {"type": "string", "description": "KITTI calib text: adds kitti_labels"}}}}
    return {"requestBody": {"required": False, "content": content}}


@router.post("/detect", response_model=DetectResponse, summary="detect objects in one point cloud",
             responses={code: {"model": ErrorResponse} for code in ERRORS}, openapi_extra=request_body_doc())
async def detect(request: Request, detector: Detector = Depends(get_detector), state: AppState = Depends(get_state),
                 point_dim: int = Query(4, ge=4, le=MAX_POINT_DIM,
                                        description="float32 values per point (application/octet-stream)"),
                 score_threshold: float | None = Query(None, ge=0, le=1),
                 nms_iou: float | None = Query(None, ge=0, le=1),
                 max_detections: int | None = Query(None, ge=1, le=1000),
                 return_points: int = Query(0, ge=0, le=MAX_RETURNED_POINTS,
                                            description="also return up to this many of the decoded points "
                                                        "(every k-th) for drawing; 0: none")):
    settings = state.settings
    started = time.perf_counter()
    extra = detector.metadata.point_columns[4:]  # what the model reads after x, y, z, intensity
    cloud = await read_cloud_request(request, DecodeLimits(point_dim, settings.max_points, settings.max_body_bytes,
                                                           extra), state.uploads)
    calib = None
    if cloud.calib is not None:
        try:
            calib = Calibration.from_text(cloud.calib)
        except ValueError:
            raise ApiError(422, "bad_calib", "calib must hold P2, R0_rect and Tr_velo_to_cam lines of numbers") \
                from None
    state.metrics.points.observe(len(cloud.points))
    decoded = time.perf_counter()
    async with state.inference_slot():
        result = await run_in_threadpool(detector.detect, cloud.points, score_threshold, nms_iou, max_detections)
    meta = detector.metadata
    return DetectResponse(
        boxes=[b.as_dict() for b in result.boxes], num_points=result.num_points,
        num_points_dropped=result.num_points_dropped,
        model={"name": meta.preset, "version": meta.versions.get("tadp", ""), "sha256": detector.sha256},
        timing_ms={"decode": (decoded - started) * 1e3, "inference": result.timing_ms["inference"],
                   "nms": result.timing_ms["nms"]},
        kitti_labels=result.kitti_labels(calib) if calib is not None else None,
        points=returned_points(cloud.points, return_points) if return_points else None)


def returned_points(points, most: int) -> list[list[float]]:
    """Every k-th point (k = ceil(N / most)) as ``[x, y, z, intensity]``, rounded to the millimetre."""
    import numpy as np

    step = max(1, -(-len(points) // most))
    chosen = np.asarray(points[::step, :4], dtype=np.float64)
    chosen = chosen[np.isfinite(chosen).all(axis=1)]
    return np.round(chosen, 3).tolist()
