"""The Open Inference Protocol (KServe V2) beside ``POST /detect``: server and model metadata, health, and
``POST /v2/models/{name}/infer``, which runs the same pipeline as ``/detect`` under the same limits, API key and
metrics. Errors are ``{"error": "message"}`` (:func:`tadp.service.errors.error_response_for`).

The model takes ``points`` (``FP32``, ``[N, C]``) and gives ``boxes`` (``FP32``, ``[K, 7]``: x, y, z, l, w, h,
yaw in the LiDAR frame; ``[K, 9]`` with vx, vy where the model predicts velocity), ``scores`` (``FP32``,
``[K]``) and ``labels`` (``INT64``, ``[K]``, indices into the metadata's ``class_names``), after rotated NMS."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

import tadp
from tadp.core.cloud_formats import MAX_POINT_DIM
from tadp.runtime.detector import Detector

from ..body import read_body
from ..deps import AppState, get_state, require_api_key
from ..errors import ApiError
from ..open_inference import HEADER_LENGTH, ProtocolError, TensorMetadata, infer_response, parse_infer_request

router = APIRouter(prefix="/v2", tags=["Open Inference Protocol (KServe V2)"])
MODEL_VERSION = "1"
EXTENSIONS = ["binary_tensor_data"]


class ErrorV2(BaseModel):
    error: str


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class Live(BaseModel):
    live: bool


class Ready(BaseModel):
    ready: bool


class TensorMeta(BaseModel):
    name: str
    datatype: str
    shape: list[int] = Field(description="-1 for a dynamic axis")


class ModelMetadataResponse(BaseModel):
    name: str
    versions: list[str]
    platform: str = Field(description="onnxruntime_onnx, or openvino")
    inputs: list[TensorMeta]
    outputs: list[TensorMeta]
    parameters: dict = Field(description="class_names: what labels index; model_sha256: the served file's")


class InferInput(BaseModel):
    """The model's one input: ``points``, ``FP32``, shape ``[N, C]``."""

    name: Literal["points"]
    shape: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=4, le=MAX_POINT_DIM)]] = Field(
        description="[N, C]: N points of C values (x, y, z, reflectance, then what the model reads after them; "
                    "columns past the model's are dropped)")
    datatype: Literal["FP32"]
    parameters: dict | None = Field(None, description="binary_data_size: the input's bytes after the header")
    data: list[float] | None = Field(None, description="N * C values, row-major (nested lists of rows are "
                                                      "accepted too); or binary_data_size instead")


class InferOutputRequest(BaseModel):
    name: str
    parameters: dict | None = Field(None, description="binary_data: return this output as binary")


class InferRequestBody(BaseModel):
    id: str | None = None
    parameters: dict | None = Field(None, description="score_threshold, nms_iou, max_detections; "
                                                      "binary_data_output")
    inputs: list[InferInput] = Field(min_length=1)
    outputs: list[InferOutputRequest] | None = None


class InferOutput(BaseModel):
    name: str
    datatype: str
    shape: list[int]
    parameters: dict | None = None
    data: list | None = None


class InferResponseBody(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[InferOutput]


def _errors(*codes: int) -> dict:
    return {code: {"model": ErrorV2} for code in codes}


def tensors(detector: Detector) -> tuple[TensorMetadata, tuple[TensorMetadata, ...]]:
    """The model's input and outputs as the protocol names them."""
    point_input = TensorMetadata("points", "FP32", (-1, detector.metadata.columns))
    outputs = (TensorMetadata("boxes", "FP32", (-1, detector.metadata.box_size)), TensorMetadata("scores", "FP32", (-1,)),
               TensorMetadata("labels", "INT64", (-1,)))
    return point_input, outputs


def served_model(name: str, version: str | None, state: AppState = Depends(get_state)) -> Detector:
    """The served detector, when ``name`` (and ``version``) name it; 404 otherwise, 503 while it loads."""
    if not state.ready or state.detector is None:
        raise ApiError(503, "not_ready", "the model is loading", {"Retry-After": "1"})
    detector = state.detector
    if name != detector.metadata.preset:
        raise ApiError(404, "unknown_model", f"unknown model {name!r}: this server serves "
                                             f"{detector.metadata.preset!r}")
    if version not in (None, "", MODEL_VERSION):
        raise ApiError(404, "unknown_model", f"model {name!r} has no version {version!r}: it has {MODEL_VERSION!r}")
    return detector


def _model(model_name: str, state: AppState = Depends(get_state)) -> Detector:
    return served_model(model_name, None, state)


def _model_version(model_name: str, model_version: str, state: AppState = Depends(get_state)) -> Detector:
    return served_model(model_name, model_version, state)


@router.get("", response_model=ServerMetadata, summary="server metadata")
async def server_metadata():
    return ServerMetadata(name="tadp", version=tadp.__version__, extensions=EXTENSIONS)


@router.get("/health/live", response_model=Live, summary="the server is alive")
async def live():
    return Live(live=True)


@router.get("/health/ready", response_model=Ready, responses=_errors(503), summary="the model is loaded")
async def ready(state: AppState = Depends(get_state)):
    if not state.ready:
        return JSONResponse({"error": "the model is loading"}, status_code=503, headers={"Retry-After": "1"})
    return Ready(ready=True)


def _metadata(detector: Detector) -> ModelMetadataResponse:
    point_input, outputs = tensors(detector)
    return ModelMetadataResponse(
        name=detector.metadata.preset, versions=[MODEL_VERSION],
        platform="onnxruntime_onnx" if detector.runtime == "onnxruntime" else detector.runtime,
        inputs=[TensorMeta(**point_input.as_dict())], outputs=[TensorMeta(**o.as_dict()) for o in outputs],
        parameters={"class_names": list(detector.metadata.class_names), "model_sha256": detector.sha256})


AUTH = [Depends(require_api_key)]


@router.get("/models/{model_name}", response_model=ModelMetadataResponse, responses=_errors(401, 404, 503),
            dependencies=AUTH, summary="model metadata")
async def model_metadata(detector: Detector = Depends(_model)):
    return _metadata(detector)


@router.get("/models/{model_name}/versions/{model_version}", response_model=ModelMetadataResponse,
            responses=_errors(401, 404, 503), dependencies=AUTH, summary="model metadata of a version")
async def model_version_metadata(detector: Detector = Depends(_model_version)):
    return _metadata(detector)


@router.get("/models/{model_name}/ready", response_model=Ready, responses=_errors(401, 404, 503),
            dependencies=[*AUTH, Depends(_model)], summary="the model is ready")
async def model_ready():
    return Ready(ready=True)  # _model answered 404 for another name and 503 while loading


@router.get("/models/{model_name}/versions/{model_version}/ready", response_model=Ready,
            responses=_errors(401, 404, 503), dependencies=[*AUTH, Depends(_model_version)],
            summary="the model version is ready")
async def model_version_ready():
    return Ready(ready=True)


async def _infer(request: Request, detector: Detector, state: AppState) -> Response:
    settings = state.settings
    body = await read_body(request, settings.max_body_bytes, state.uploads)
    point_input, outputs = tensors(detector)
    try:
        parsed = parse_infer_request(body, request.headers.get(HEADER_LENGTH), point_input, outputs,
                                     detector.metadata.columns, MAX_POINT_DIM, settings.max_points)
    except ProtocolError as error:
        code = "too_many_points" if error.status == 413 else "bad_infer_request"
        raise ApiError(error.status, code, error.message) from None
    state.metrics.points.observe(len(parsed.points))
    async with state.inference_slot():
        result = await run_in_threadpool(detector.detect, parsed.points, parsed.parameters.get("score_threshold"),
                                         parsed.parameters.get("nms_iou"), parsed.parameters.get("max_detections"))
    content, headers = infer_response(
        detector.metadata.preset, MODEL_VERSION, parsed,
        {"boxes": result.array, "scores": result.scores, "labels": result.labels},
        {o.name: o.datatype for o in outputs})
    return Response(content, headers=headers, media_type=headers["content-type"])


def _inlined(schema: dict) -> dict:
    """A pydantic JSON schema with its ``$defs`` written in place (the OpenAPI document has no such section)."""
    defs = schema.pop("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            if set(node) == {"$ref"} and node["$ref"].startswith("#/$defs/"):
                return walk(defs[node["$ref"].rsplit("/", 1)[1]])
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


# The body is read by the route itself (a JSON header, then binary tensor data where the request says so); its
# JSON form is documented here so that clients and the fuzz tests see it.
INFER_DOC = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": _inlined(InferRequestBody.model_json_schema())},
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"},
                                 "description": "a JSON header of Inference-Header-Content-Length bytes, then the "
                                                "inputs' binary data"}}}}
INFER_RESPONSES = {200: {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
                         "description": "the outputs: JSON, or a JSON header and binary data"},
                   **_errors(400, 401, 404, 408, 413, 415, 503)}


@router.post("/models/{model_name}/infer", response_model=InferResponseBody, responses=INFER_RESPONSES,
             openapi_extra=INFER_DOC, dependencies=AUTH, summary="detect objects in one point cloud")
async def infer(request: Request, detector: Detector = Depends(_model), state: AppState = Depends(get_state)):
    return await _infer(request, detector, state)


@router.post("/models/{model_name}/versions/{model_version}/infer", response_model=InferResponseBody,
             responses=INFER_RESPONSES, openapi_extra=INFER_DOC, dependencies=AUTH,
             summary="detect objects in one point cloud, with a model version")
async def infer_version(request: Request, detector: Detector = Depends(_model_version),
                        state: AppState = Depends(get_state)):
    return await _infer(request, detector, state)
