"""The Open Inference Protocol (KServe V2) over REST: an infer request's framing in, an infer response's out.

A request is a JSON header, optionally followed by the binary tensor extension's data: the header's length is
the ``Inference-Header-Content-Length`` header, and each input that carries ``parameters.binary_data_size`` takes
that many bytes of what follows, in input order (little-endian, row-major). A response is JSON, or a JSON header
followed by the binary data of the outputs that asked for it (``parameters.binary_data`` per output, or the
request's ``binary_data_output``).

This module only parses and builds; :mod:`tadp.service.routes.open_inference` runs the model. Every malformed
request raises :class:`ProtocolError` with the status the protocol calls for (400, or 413 past a limit)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ProtocolError", "InferRequest", "OutputSpec", "TensorMetadata", "parse_infer_request", "infer_response",
           "HEADER_LENGTH", "DATATYPES"]

HEADER_LENGTH = "inference-header-content-length"
# The protocol's datatypes this model's tensors have, as numpy dtypes (little-endian on the wire).
DATATYPES = {"INT64": "<i8", "FP32": "<f4"}
# Request parameters the pipeline reads: name -> (type, lowest, highest), as POST /detect's query parameters.
PIPELINE_PARAMETERS = {"score_threshold": (float, 0.0, 1.0), "nms_iou": (float, 0.0, 1.0),
                       "max_detections": (int, 1, 1000)}


class ProtocolError(ValueError):
    """A request the protocol refuses: ``status`` (400, 413) and a message that says what was wrong."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


@dataclass(frozen=True)
class TensorMetadata:
    """One input or output of the model metadata: ``shape`` with -1 for a dynamic axis."""

    name: str
    datatype: str
    shape: tuple[int, ...]

    def as_dict(self) -> dict:
        return {"name": self.name, "datatype": self.datatype, "shape": list(self.shape)}


@dataclass(frozen=True)
class OutputSpec:
    name: str
    binary: bool


@dataclass
class InferRequest:
    """A parsed infer request: the points ``[N, C]`` float32, the pipeline's parameters (only those given), the
    outputs to return in order, and the request id to echo."""

    points: np.ndarray
    parameters: dict = field(default_factory=dict)
    outputs: list[OutputSpec] = field(default_factory=list)
    id: str | None = None


def _header(body: bytes, header_length: str | None) -> tuple[dict, bytes]:
    if header_length is None:
        header, binary = body, b""
    else:
        try:
            length = int(header_length)
        except ValueError:
            raise ProtocolError(400, f"Inference-Header-Content-Length {header_length!r} is not a number") from None
        if not 0 <= length <= len(body):
            raise ProtocolError(400, f"Inference-Header-Content-Length is {length}, but the body has {len(body)} "
                                     f"bytes")
        header, binary = body[:length], body[length:]
    try:
        request = json.loads(header)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise ProtocolError(400, f"the request header is not JSON: {error}") from None
    if not isinstance(request, dict):
        raise ProtocolError(400, "the request header must be a JSON object")
    return request, binary


def _object(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(400, f"{where} must be a JSON object")
    return value


def _count(value) -> int | None:
    """A JSON integer (``4`` or ``4.0``: JSON does not tell them apart) as an int; None for anything else."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
        return None
    return int(value) if value >= 0 else None


def _shape(value, where: str) -> tuple[int, ...]:
    shape = tuple(_count(v) for v in value) if isinstance(value, list) else (None,)
    if None in shape:
        raise ProtocolError(400, f"{where}: shape must be a list of non-negative integers, got {value!r}")
    return shape


def _pipeline_parameters(parameters: dict) -> dict:
    out = {}
    for name, (kind, low, high) in PIPELINE_PARAMETERS.items():
        if name not in parameters:
            continue
        value = parameters[name]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number or (kind is int and (not float(value).is_integer())) or not math.isfinite(value) \
                or not low <= value <= high:
            raise ProtocolError(400, f"parameter {name} must be {'an integer' if kind is int else 'a number'} "
                                     f"from {low} to {high}, got {value!r}")
        out[name] = kind(value)
    return out


def _flag(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ProtocolError(400, f"{where} must be true or false, got {value!r}")
    return value


def _points(spec: dict, binary: memoryview, offset: int, point_input: TensorMetadata, min_columns: int,
            max_columns: int, max_points: int) -> tuple[np.ndarray, int]:
    """The points input ``[N, C]`` float32 and the offset past its binary data."""
    name = point_input.name
    datatype = spec.get("datatype")
    if datatype != point_input.datatype:
        raise ProtocolError(400, f"input {name!r} must be {point_input.datatype}, got {datatype!r}")
    shape = _shape(spec.get("shape"), f"input {name!r}")
    if len(shape) != 2:
        raise ProtocolError(400, f"input {name!r} must be [N, C] (rank 2), got shape {list(shape)}")
    if not min_columns <= shape[1] <= max_columns:
        raise ProtocolError(400, f"input {name!r} must have {min_columns} to {max_columns} columns (x, y, z, "
                                 f"reflectance, ...), got {shape[1]}")
    if shape[0] > max_points:
        raise ProtocolError(413, f"{shape[0]} points exceed the limit of {max_points}")
    count = shape[0] * shape[1]
    parameters = _object(spec.get("parameters"), f"input {name!r} parameters")
    if "binary_data_size" in parameters:
        if "data" in spec:
            raise ProtocolError(400, f"input {name!r} has both data and binary_data_size")
        size = _count(parameters["binary_data_size"])
        if size is None:
            raise ProtocolError(400, f"input {name!r}: binary_data_size must be a non-negative integer")
        if offset + size > len(binary):
            raise ProtocolError(400, f"input {name!r}: binary_data_size {size} runs past the body's binary data "
                                     f"({len(binary) - offset} bytes left)")
        if size != count * 4:
            raise ProtocolError(400, f"input {name!r}: shape {list(shape)} of FP32 is {count * 4} bytes, "
                                     f"binary_data_size says {size}")
        points = np.frombuffer(binary[offset:offset + size], dtype="<f4").reshape(shape)
        return points.astype(np.float32), offset + size
    if "data" not in spec:
        raise ProtocolError(400, f"input {name!r} has neither data nor binary_data_size")
    data = spec["data"]
    if not isinstance(data, list):
        raise ProtocolError(400, f"input {name!r}: data must be a list of numbers (flat or nested row-major)")
    try:
        values = np.asarray(data)
    except (ValueError, TypeError, OverflowError, RecursionError):
        values = None
    if values is None or values.dtype.kind not in "iuf":  # strings, booleans, nulls or a ragged nesting
        raise ProtocolError(400, f"input {name!r}: data must be numbers in a flat or evenly nested list")
    if values.size != count:
        raise ProtocolError(400, f"input {name!r}: shape {list(shape)} needs {count} values, data has {values.size}")
    with np.errstate(over="ignore"):  # past float32's range: infinite, then dropped as non-finite
        return values.reshape(shape).astype(np.float32), offset


def parse_infer_request(body: bytes, header_length: str | None, point_input: TensorMetadata,
                        outputs: tuple[TensorMetadata, ...], min_columns: int, max_columns: int,
                        max_points: int) -> InferRequest:
    """Parse and check one infer request against the model's one input and its outputs."""
    request, binary = _header(body, header_length)
    inputs = request.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise ProtocolError(400, "the request needs a non-empty list of inputs")
    points, offset = None, 0
    view = memoryview(binary)
    for spec in inputs:
        if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
            raise ProtocolError(400, "every input must be an object with a name")
        if spec["name"] != point_input.name:
            raise ProtocolError(400, f"unknown input {spec['name']!r}: the model takes {point_input.name!r}")
        if points is not None:
            raise ProtocolError(400, f"input {point_input.name!r} is given twice")
        points, offset = _points(spec, view, offset, point_input, min_columns, max_columns, max_points)
    if offset != len(binary):
        raise ProtocolError(400, f"the body has {len(binary)} bytes after the header, but the inputs' "
                                 f"binary_data_size add up to {offset}")
    parameters = _object(request.get("parameters"), "parameters")
    binary_default = _flag(parameters.get("binary_data_output", False), "parameter binary_data_output")
    known = {o.name for o in outputs}
    wanted = request.get("outputs")
    if wanted is None:
        specs = [OutputSpec(o.name, binary_default) for o in outputs]
    else:
        if not isinstance(wanted, list):
            raise ProtocolError(400, "outputs must be a list of {\"name\": ...} objects")
        specs = []
        for item in wanted:
            if not isinstance(item, dict) or item.get("name") not in known:
                name = item.get("name") if isinstance(item, dict) else item
                raise ProtocolError(400, f"unknown output {name!r}: the model gives {sorted(known)}")
            flags = _object(item.get("parameters"), f"output {item['name']!r} parameters")
            specs.append(OutputSpec(item["name"], _flag(flags.get("binary_data", binary_default),
                                                        f"output {item['name']!r} binary_data")))
    request_id = request.get("id")
    if request_id is not None and not isinstance(request_id, str):
        raise ProtocolError(400, "id must be a string")
    return InferRequest(points, _pipeline_parameters(parameters), specs, request_id)


def infer_response(model_name: str, model_version: str, request: InferRequest, tensors: dict[str, np.ndarray],
                   datatypes: dict[str, str]) -> tuple[bytes, dict[str, str]]:
    """The response body and its headers: JSON alone, or a JSON header and the binary outputs after it."""
    outputs, blobs = [], []
    for spec in request.outputs:
        array = np.ascontiguousarray(tensors[spec.name], dtype=DATATYPES[datatypes[spec.name]])
        entry = {"name": spec.name, "datatype": datatypes[spec.name], "shape": list(array.shape)}
        if spec.binary:
            blob = array.tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            entry["data"] = array.reshape(-1).tolist()
        outputs.append(entry)
    response = {"model_name": model_name, "model_version": model_version, "outputs": outputs}
    if request.id is not None:
        response["id"] = request.id
    header = json.dumps(response, separators=(",", ":")).encode()
    if not blobs:
        return header, {"content-type": "application/json"}
    return header + b"".join(blobs), {"content-type": "application/octet-stream",
                                      HEADER_LENGTH: str(len(header))}
