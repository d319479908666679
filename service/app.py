"""The HTTP API: ``POST /detect`` and health, readiness, metrics and model endpoints.

A thin app: the onnxruntime session is created once in the lifespan, warmed up, shared by all requests and run
in a worker thread; body formats are decoded by :mod:`tadp.runtime.pointcloud_io`; limits come from
:class:`Settings`. Every rejection is a JSON error ``{"error": {"code", "message"}}`` with a 4xx status.
"""

from __future__ import annotations

import email.parser
import email.policy
import hmac
import time
import zlib
from contextlib import asynccontextmanager
from pathlib import Path

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

import tadp
from tadp.runtime.detector import Detector
from tadp.runtime.nms import rotated_nms
from tadp.runtime.pointcloud_io import FORMATS, CloudFormatError, CloudTooLarge, CloudUnsupported, decode_cloud

from .metrics import Metrics
from .schemas import DetectResponse, ErrorResponse, Health, ModelInfo
from .settings import Settings

__all__ = ["create_app", "ApiError"]

MEDIA_TYPES = {"application/octet-stream": "bin", "application/x-npy": "npy", "application/npy": "npy",
               "application/x-pcd": "pcd", "application/pcd": "pcd", "text/x-pcd": "pcd", "application/x-ply": "ply",
               "application/ply": "ply", "text/x-ply": "ply"}
EXEMPT = {"/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/redoc"}
ERRORS = {400: ErrorResponse, 401: ErrorResponse, 413: ErrorResponse, 415: ErrorResponse, 422: ErrorResponse,
          503: ErrorResponse}


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict | None = None):
        self.status, self.code, self.message, self.headers = status, code, message, headers or {}


def _error(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


async def _read_body(request: Request, limit: int) -> bytes:
    """The body, inflated if gzip-encoded, refused with 413 as soon as it passes ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > limit:
                raise ApiError(413, "body_too_large", f"body of {declared} bytes exceeds the limit of {limit}")
        except ValueError:
            raise ApiError(400, "bad_content_length", "Content-Length is not a number") from None
    encoding = request.headers.get("content-encoding", "identity").lower()
    if encoding not in ("identity", "gzip"):
        raise ApiError(415, "unsupported_encoding", f"Content-Encoding {encoding!r}: use gzip or none")
    inflater = zlib.decompressobj(16 + zlib.MAX_WBITS) if encoding == "gzip" else None
    chunks, size = [], 0
    async for chunk in request.stream():
        if inflater is not None:
            try:
                chunk = inflater.decompress(chunk, limit - size + 1)
                if inflater.unconsumed_tail:
                    raise ApiError(413, "body_too_large", f"gzip body inflates past the limit of {limit} bytes")
            except zlib.error:
                raise ApiError(400, "bad_gzip", "the body is not valid gzip") from None
        size += len(chunk)
        if size > limit:
            raise ApiError(413, "body_too_large", f"body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    if inflater is not None and not inflater.eof and size:
        raise ApiError(400, "bad_gzip", "the gzip body is truncated")
    return b"".join(chunks)


def _multipart(body: bytes, content_type: str) -> tuple[bytes, str, str | None]:
    """The file field (bytes, format from its file name) and an optional ``calib`` field of a form."""
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        b"Content-Type: " + content_type.encode("latin1") + b"\r\n\r\n" + body)
    if not message.is_multipart():
        raise ApiError(422, "bad_multipart", "malformed multipart/form-data body")
    cloud, kind, calib = None, None, None
    for part in message.iter_parts():
        name = part.get_param("name", header="content-disposition")
        filename = part.get_filename()
        payload = part.get_payload(decode=True) or b""
        if name == "calib":
            calib = payload.decode("utf-8", "replace")
        elif filename is not None:
            if cloud is not None:
                raise ApiError(422, "bad_multipart", "send one file field")
            kind = FORMATS.get(Path(filename).suffix.lower())
            if kind is None:
                raise ApiError(415, "unsupported_media_type",
                               f"file {Path(filename).name!r}: use .bin, .npy, .pcd or .ply")
            cloud = payload
    if cloud is None:
        raise ApiError(422, "bad_multipart", "the form has no file field")
    return cloud, kind, calib


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = Metrics()
    state: dict = {"detector": None, "ready": False, "in_flight": 0}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        detector = Detector(settings.model_path, threads=settings.threads)
        state["detector"] = detector
        await run_in_threadpool(detector.detect, np.zeros((100, 4), np.float32))  # warm-up
        state["ready"] = True
        yield
        state["ready"] = False

    app = FastAPI(title="tadp", version=tadp.__version__, lifespan=lifespan,
                  description="LiDAR 3-D car detection from one standard-operator ONNX file, on the CPU.")

    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError):
        metrics.errors.labels(exc.code).inc()
        return _error(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        fields = "; ".join(f"{'.'.join(str(p) for p in e['loc'][1:])}: {e['msg']}" for e in exc.errors())
        metrics.errors.labels("bad_parameter").inc()
        return _error(422, "bad_parameter", fields or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        return _error(exc.status_code, "http_error", str(exc.detail))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):  # never leak paths or traces
        metrics.errors.labels("internal").inc()
        return _error(500, "internal", "internal error")

    @app.middleware("http")
    async def guard(request: Request, call_next):
        path = request.url.path
        start = time.perf_counter()
        if path in EXEMPT:
            response = await call_next(request)
        elif settings.api_key and not hmac.compare_digest(request.headers.get("x-api-key", "").encode(),
                                                           settings.api_key.encode()):
            metrics.errors.labels("unauthorized").inc()
            response = _error(401, "unauthorized", "missing or wrong X-API-Key")
        elif state["in_flight"] >= settings.max_concurrency:
            metrics.errors.labels("busy").inc()
            response = _error(503, "busy", f"{settings.max_concurrency} requests in progress; retry shortly",
                              {"Retry-After": "1"})
        else:
            state["in_flight"] += 1
            metrics.in_flight.inc()
            try:
                response = await call_next(request)
            finally:
                state["in_flight"] -= 1
                metrics.in_flight.dec()
        metrics.requests.labels(path if path in EXEMPT or path in ("/detect", "/v1/model") else "other",
                                str(response.status_code)).inc()
        metrics.latency.labels(path if path in ("/detect", "/v1/model") else "other").observe(
            time.perf_counter() - start)
        return response

    @app.get("/healthz", response_model=Health, summary="the process is alive")
    async def healthz():
        return Health(status="ok")

    @app.get("/readyz", response_model=Health, responses={503: {"model": ErrorResponse}},
             summary="the model is loaded and warmed up")
    async def readyz():
        if not state["ready"]:
            return _error(503, "not_ready", "the model is loading")
        return Health(status="ready")

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def prometheus():
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/model", response_model=ModelInfo, responses={401: {"model": ErrorResponse}},
             summary="the served file's metadata")
    async def model_info():
        detector: Detector = state["detector"]
        return ModelInfo(name=detector.path.name, sha256=detector.sha256, metadata=detector.metadata.raw)

    @app.post(
        "/detect", response_model=DetectResponse, summary="detect cars in one point cloud",
        responses={code: {"model": model} for code, model in ERRORS.items()},
        openapi_extra={"requestBody": {"required": True, "content": {
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"},
                                         "description": "little-endian float32, point_dim values per point"},
            "application/x-npy": {"schema": {"type": "string", "format": "binary"},
                                  "description": ".npy array [N, >= 4], float32 or float64 (no pickle)"},
            "application/x-pcd": {"schema": {"type": "string", "format": "binary"},
                                  "description": "PCD ascii / binary / binary_compressed; x, y, z, intensity"},
            "application/x-ply": {"schema": {"type": "string", "format": "binary"},
                                  "description": "PLY ascii / binary; vertex x, y, z, intensity"},
            "multipart/form-data": {"schema": {"type": "object", "properties": {
                "file": {"type": "string", "format": "binary", "description": ".bin, .npy, .pcd or .ply"},
                "calib": {"type": "string", "description": "KITTI calib text: adds kitti_labels"}}}},
        }}})
    async def detect(request: Request,
                     point_dim: int = Query(4, ge=4, le=64, description="float32 values per point (octet-stream)"),
                     score_threshold: float | None = Query(None, ge=0, le=1),
                     nms_iou: float | None = Query(None, ge=0, le=1),
                     max_detections: int | None = Query(None, ge=1, le=1000)):
        if not state["ready"]:
            raise ApiError(503, "not_ready", "the model is loading", {"Retry-After": "1"})
        content_type = request.headers.get("content-type", "application/octet-stream")
        media = content_type.split(";")[0].strip().lower()
        if media != "multipart/form-data" and media not in MEDIA_TYPES:
            raise ApiError(415, "unsupported_media_type",
                           f"Content-Type {media!r}: use {', '.join(MEDIA_TYPES)} or multipart/form-data")
        started = time.perf_counter()
        body = await _read_body(request, settings.max_body_bytes)
        calib = None
        if media == "multipart/form-data":
            body, kind, calib = _multipart(body, content_type)
        else:
            kind = MEDIA_TYPES[media]
        try:
            points = decode_cloud(body, kind, point_dim, settings.max_points, settings.max_body_bytes)
        except CloudTooLarge as error:
            raise ApiError(413, "cloud_too_large", str(error)) from None
        except CloudUnsupported as error:
            raise ApiError(415, "unsupported_media_type", str(error)) from None
        except CloudFormatError as error:
            raise ApiError(422, "bad_cloud", str(error)) from None
        finite = np.isfinite(points).all(axis=1)
        dropped = int(len(points) - finite.sum())
        clean = points[finite] if dropped else points
        metrics.points.observe(len(points))
        decoded = time.perf_counter()
        detector: Detector = state["detector"]
        result = await run_in_threadpool(detector.detect, clean, score_threshold, nms_iou, max_detections)
        boxes = [b for b in result.boxes if np.isfinite([b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score]).all()]
        kitti = _kitti_labels(boxes, calib) if calib is not None else None
        meta = detector.metadata
        return DetectResponse(
            boxes=[{**b.as_dict(), "label": b.name} for b in boxes], num_points=len(points),
            num_points_dropped=dropped,
            model={"name": meta.preset, "version": meta.versions.get("tadp", ""), "sha256": detector.sha256},
            timing_ms={"decode": (decoded - started) * 1e3, "inference": result.timing_ms["inference"],
                       "nms": result.timing_ms["nms"]},
            kitti_labels=kitti)

    return app


def _kitti_labels(boxes, calib_text: str) -> str:
    from tadp.runtime.kitti import Calibration, format_label
    from tadp.runtime.labels_out import lidar_predictions_to_objects

    try:
        calib = Calibration.from_text(calib_text)
    except ValueError:
        raise ApiError(422, "bad_calib", "calib must hold P2, R0_rect and Tr_velo_to_cam lines of numbers") from None
    array = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw] for b in boxes]).reshape(-1, 7)
    objects = lidar_predictions_to_objects(array, np.array([b.score for b in boxes]),
                                           np.array([b.label for b in boxes]),
                                           {b.label: b.name for b in boxes}, calib)
    return "".join(format_label(o) + "\n" for o in objects)
