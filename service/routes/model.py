"""``GET /v1/model``: the served file's metadata."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tadp.runtime.detector import Detector

from ..deps import get_detector, require_api_key
from ..schemas import ErrorResponse, ModelInfo

router = APIRouter(dependencies=[Depends(require_api_key)])


@router.get("/v1/model", response_model=ModelInfo, responses={401: {"model": ErrorResponse}},
            summary="the served file's metadata")
async def model_info(detector: Detector = Depends(get_detector)):
    return ModelInfo(name=detector.path.name, sha256=detector.sha256, runtime=detector.runtime,
                     precision=getattr(detector.backend, "precision", "f32"),
                     file_precision=detector.metadata.precision,
                     operating_threshold=detector.post.operating_threshold, metadata=detector.metadata.raw)
