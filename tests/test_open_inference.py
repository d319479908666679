"""The Open Inference Protocol (KServe V2) beside ``/detect``: framing and errors in process, then a live
``tadp serve`` driven by Triton's own client (``tritonclient.http``), whose boxes must equal ``/detect``'s on the
real KITTI frames."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from support import FRAMES, app_client, load_frame, running_server

MODEL = "tadp_lite_kitti_car"
INFER = f"/v2/models/{MODEL}/infer"
OCTET = {"Content-Type": "application/octet-stream"}
MAX_POINTS = 150_000


@pytest.fixture(scope="module")
def client(shipped_onnx):
    with app_client(shipped_onnx[0], max_body_bytes=8 << 20, max_points=MAX_POINTS) as c:
        yield c


@pytest.fixture(scope="module")
def frame(kitti_dir):
    return load_frame(kitti_dir, "000008")


def binary_request(points: np.ndarray, binary_output=True, **header) -> tuple[bytes, dict]:
    spec = {"name": "points", "shape": list(points.shape), "datatype": "FP32",
            "parameters": {"binary_data_size": points.nbytes}}
    body = {"inputs": [spec], "parameters": {"binary_data_output": binary_output}, **header}
    head = json.dumps(body).encode()
    return head + points.astype("<f4").tobytes(), {"Inference-Header-Content-Length": str(len(head))}


def read_response(response) -> tuple[dict, dict[str, np.ndarray]]:
    """The response header and its outputs as arrays, JSON or binary, by the protocol's rules."""
    assert response.status_code == 200, response.text
    length = response.headers.get("inference-header-content-length")
    content = response.content
    head = json.loads(content if length is None else content[:int(length)])
    offset = 0 if length is None else int(length)
    arrays = {}
    for output in head["outputs"]:
        dtype = {"FP32": "<f4", "INT64": "<i8"}[output["datatype"]]
        if "data" in output:
            arrays[output["name"]] = np.array(output["data"], dtype).reshape(output["shape"])
        else:
            size = output["parameters"]["binary_data_size"]
            arrays[output["name"]] = np.frombuffer(content[offset:offset + size], dtype).reshape(output["shape"])
            offset += size
    assert offset == (0 if length is None else len(content))
    return head, arrays


def detect_arrays(client_or_base, points: np.ndarray) -> dict[str, np.ndarray]:
    """``POST /detect``'s boxes as the V2 outputs would hold them."""
    if isinstance(client_or_base, str):
        import httpx

        r = httpx.post(client_or_base + "/detect", content=points.tobytes(), headers=OCTET, timeout=120)
    else:
        r = client_or_base.post("/detect", content=points.tobytes(), headers=OCTET)
    assert r.status_code == 200, r.text
    boxes = r.json()["boxes"]
    return {"boxes": np.array([[b[k] for k in "x y z l w h yaw".split()] for b in boxes], np.float32).reshape(-1, 7),
            "scores": np.array([b["score"] for b in boxes], np.float32),
            "labels": np.array([["Car"].index(b["label"]) for b in boxes], np.int64)}


def assert_same(got: dict, expected: dict):
    assert set(got) == set(expected)
    for name in expected:
        assert got[name].shape == expected[name].shape, name
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)


def assert_v2_error(response, status):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and isinstance(body["error"], str) and body["error"]
    assert "Traceback" not in body["error"] and ".py" not in body["error"]
    return body["error"]


def test_server_and_model_metadata_and_health(client):
    assert client.get("/v2").json() == {"name": "tadp", "version": "0.1.0", "extensions": ["binary_tensor_data"]}
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    meta = client.get(f"/v2/models/{MODEL}").json()
    assert meta == client.get(f"/v2/models/{MODEL}/versions/1").json()
    assert {k: meta[k] for k in ("name", "versions", "platform", "inputs", "outputs")} == {
        "name": MODEL, "versions": ["1"], "platform": "onnxruntime_onnx",
        "inputs": [{"name": "points", "datatype": "FP32", "shape": [-1, 4]}],
        "outputs": [{"name": "boxes", "datatype": "FP32", "shape": [-1, 7]},
                    {"name": "scores", "datatype": "FP32", "shape": [-1]},
                    {"name": "labels", "datatype": "INT64", "shape": [-1]}]}
    assert meta["parameters"]["class_names"] == ["Car"] and len(meta["parameters"]["model_sha256"]) == 64
    assert client.get(f"/v2/models/{MODEL}/ready").json() == {"ready": True}
    assert client.get(f"/v2/models/{MODEL}/versions/1/ready").status_code == 200


def test_binary_and_json_infer_equal_detect(client, frame):
    expected = detect_arrays(client, frame)
    assert len(expected["boxes"]) > 0
    body, headers = binary_request(frame, id="frame-000008")
    head, arrays = read_response(client.post(INFER, content=body, headers=headers))
    assert head["id"] == "frame-000008" and head["model_name"] == MODEL and head["model_version"] == "1"
    assert_same(arrays, expected)
    json_body = {"inputs": [{"name": "points", "shape": list(frame.shape), "datatype": "FP32",
                             "data": frame.reshape(-1).tolist()}]}
    r = client.post(f"/v2/models/{MODEL}/versions/1/infer", json=json_body)
    assert r.headers["content-type"] == "application/json" and "id" not in r.json()
    assert_same(read_response(r)[1], expected)
    json_body["inputs"][0]["data"] = frame.tolist()  # nested row-major is the same tensor
    assert_same(read_response(client.post(INFER, json=json_body))[1], expected)
    # gzip-encoded, as tritonclient sends with request_compression_algorithm="gzip"
    zipped = gzip.compress(body)
    r = client.post(INFER, content=zipped, headers={**headers, "Content-Encoding": "gzip"})
    assert_same(read_response(r)[1], expected)


def test_requested_outputs_parameters_and_empty_clouds(client, frame):
    request = {"inputs": [{"name": "points", "shape": list(frame.shape), "datatype": "FP32",
                           "parameters": {"binary_data_size": frame.nbytes}}],
               "outputs": [{"name": "scores"}, {"name": "boxes", "parameters": {"binary_data": True}}]}
    head = json.dumps(request).encode()
    r = client.post(INFER, content=head + frame.tobytes(), headers={"Inference-Header-Content-Length": str(len(head))})
    meta, arrays = read_response(r)
    assert [o["name"] for o in meta["outputs"]] == ["scores", "boxes"]
    assert "data" in meta["outputs"][0] and "parameters" in meta["outputs"][1]  # as each output asked
    expected = detect_arrays(client, frame)
    np.testing.assert_array_equal(arrays["scores"], expected["scores"])
    # The pipeline's parameters, as /detect's query: a higher threshold keeps only the boxes above it.
    cut = float(np.median(expected["scores"]))
    body, headers = binary_request(frame, parameters={"score_threshold": cut, "binary_data_output": True})
    kept = read_response(client.post(INFER, content=body, headers=headers))[1]
    assert_same(kept, {k: v[expected["scores"] >= cut] for k, v in expected.items()})
    body, headers = binary_request(frame, parameters={"max_detections": 1, "nms_iou": 0.1})
    assert len(read_response(client.post(INFER, content=body, headers=headers))[1]["boxes"]) == 1
    empty = {"inputs": [{"name": "points", "shape": [0, 4], "datatype": "FP32", "data": []}]}
    assert read_response(client.post(INFER, json=empty))[1]["boxes"].shape == (0, 7)
    five = {"inputs": [{"name": "points", "shape": [2, 5], "datatype": "FP32", "data": [1, 2, 3, 0.5, 9] * 2}]}
    assert client.post(INFER, json=five).status_code == 200  # columns past the model's are dropped, as /detect


def _header(spec=None, **request):
    spec = {"name": "points", "shape": [2, 4], "datatype": "FP32", "data": [1.0] * 8} if spec is None else spec
    return {"inputs": [spec], **request}


def _binary(head: dict, payload: bytes, length_delta: int = 0):
    text = json.dumps(head).encode()
    return text + payload, {"Inference-Header-Content-Length": str(len(text) + length_delta)}


POINTS_8 = np.ones((2, 4), "<f4").tobytes()
BAD = {
    "unknown model": ("/v2/models/pointpillar/infer", _header(), None, 404),
    "unknown version": (f"/v2/models/{MODEL}/versions/7/infer", _header(), None, 404),
    "not JSON": (INFER, b"{inputs", {}, 400),
    "no inputs": (INFER, {"inputs": []}, None, 400),
    "unknown input": (INFER, _header({"name": "cloud", "shape": [2, 4], "datatype": "FP32", "data": [0] * 8}), None, 400),
    "input twice": (INFER, {"inputs": [_header()["inputs"][0]] * 2}, None, 400),
    "wrong datatype": (INFER, _header({"name": "points", "shape": [2, 4], "datatype": "FP64", "data": [0] * 8}), None,
                       400),
    "wrong rank": (INFER, _header({"name": "points", "shape": [8], "datatype": "FP32", "data": [0] * 8}), None, 400),
    "too few columns": (INFER, _header({"name": "points", "shape": [2, 3], "datatype": "FP32", "data": [0] * 6}), None,
                        400),
    "negative shape": (INFER, _header({"name": "points", "shape": [-1, 4], "datatype": "FP32", "data": []}), None, 400),
    "data of the wrong size": (INFER, _header({"name": "points", "shape": [3, 4], "datatype": "FP32",
                                               "data": [0] * 8}), None, 400),
    "ragged data": (INFER, _header({"name": "points", "shape": [2, 4], "datatype": "FP32",
                                    "data": [[1, 2, 3, 4], [1, 2]]}), None, 400),
    "strings as data": (INFER, _header({"name": "points", "shape": [1, 4], "datatype": "FP32",
                                        "data": ["1", "2", "3", "4"]}), None, 400),
    "no data": (INFER, _header({"name": "points", "shape": [2, 4], "datatype": "FP32"}), None, 400),
    "truncated binary body": (INFER, *_binary(_header({"name": "points", "shape": [2, 4], "datatype": "FP32",
                                                       "parameters": {"binary_data_size": 32}}), POINTS_8[:20]), 400),
    "lying binary_data_size": (INFER, *_binary(_header({"name": "points", "shape": [2, 4], "datatype": "FP32",
                                                        "parameters": {"binary_data_size": 16}}), POINTS_8), 400),
    "binary data nobody claims": (INFER, *_binary(_header(), POINTS_8), 400),
    "header length past the body": (INFER, *_binary(_header(), b"", length_delta=10), 400),
    "header length not a number": (INFER, json.dumps(_header()).encode(), {"Inference-Header-Content-Length": "x"},
                                   400),
    "unknown output": (INFER, _header(outputs=[{"name": "masks"}]), None, 400),
    "threshold above 1": (INFER, _header(parameters={"score_threshold": 2}), None, 400),
    "fractional max_detections": (INFER, _header(parameters={"max_detections": 2.5}), None, 400),
    "binary_data_output not a flag": (INFER, _header(parameters={"binary_data_output": "yes"}), None, 400),
    "too many points": (INFER, _header({"name": "points", "shape": [MAX_POINTS + 1, 4], "datatype": "FP32",
                                        "parameters": {"binary_data_size": 0}}), None, 413),
    "body too large": (INFER, b"x" * ((8 << 20) + 1), {}, 413),
    "deflate body": (INFER, json.dumps(_header()).encode(), {"Content-Encoding": "deflate"}, 415),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_requests_get_the_protocols_error_and_lose_nothing(client, frame, case):
    path, body, headers, status = BAD[case]
    if isinstance(body, dict):
        r = client.post(path, json=body) if headers is None else client.post(path, content=json.dumps(body), headers=headers)
    else:
        r = client.post(path, content=body, headers=headers or {})
    assert_v2_error(r, status)
    small = frame[:2000]
    body, headers = binary_request(small)
    assert_same(read_response(client.post(INFER, content=body, headers=headers))[1], detect_arrays(client, small))


def test_unknown_models_and_routes_under_v2_are_404_in_the_protocols_shape(client):
    assert_v2_error(client.get("/v2/models/nope"), 404)
    assert_v2_error(client.get(f"/v2/models/{MODEL}/versions/2"), 404)
    assert_v2_error(client.get("/v2/models/nope/ready"), 404)
    assert_v2_error(client.get("/v2/repository/index"), 404)
    assert client.get("/nope").json()["error"]["code"] == "http_error"  # /detect's API keeps its own shape


def test_api_key_limits_and_metrics_are_the_services(shipped_onnx, frame):
    with app_client(shipped_onnx[0], api_key="s3cret") as c:
        assert c.get("/v2/health/live").status_code == 200 and c.get("/v2").status_code == 200
        assert "X-API-Key" in assert_v2_error(c.get(f"/v2/models/{MODEL}"), 401)
        body, headers = binary_request(frame[:500])
        assert_v2_error(c.post(INFER, content=body, headers=headers), 401)
        r = c.post(INFER, content=body, headers={**headers, "X-API-Key": "s3cret"})
        assert r.status_code == 200
        metrics = c.get("/metrics").text
        assert 'tadp_requests_total{path="/v2/models/{model_name}/infer",status="200"} 1.0' in metrics
        assert 'tadp_requests_total{path="/v2/models/{model_name}/infer",status="401"} 1.0' in metrics


def test_inference_counts_against_the_concurrency_limit_and_metadata_does_not(shipped_onnx, frame):
    with app_client(shipped_onnx[0], max_concurrency=1) as c:
        c.app.state.tadp.in_flight = 1  # one request in progress
        body, headers = binary_request(frame[:500])
        r = c.post(INFER, content=body, headers=headers)
        assert_v2_error(r, 503)
        assert r.headers["retry-after"] == "1"
        assert c.get(f"/v2/models/{MODEL}").status_code == 200 and c.get("/v2/health/ready").status_code == 200


# --- Triton's own client against a live server -------------------------------------------------------------------

@pytest.fixture(scope="module")
def live(shipped_onnx):
    with running_server(shipped_onnx[0], max_points=MAX_POINTS) as (base, _):
        yield base


def triton(base: str):
    import tritonclient.http as httpclient

    return httpclient.InferenceServerClient(base.removeprefix("http://"), network_timeout=120.0)


def triton_infer(client, points: np.ndarray, binary: bool, **kwargs):
    import tritonclient.http as httpclient

    data = httpclient.InferInput("points", list(points.shape), "FP32")
    data.set_data_from_numpy(points, binary_data=binary)
    outputs = [httpclient.InferRequestedOutput(name, binary_data=binary) for name in ("boxes", "scores", "labels")]
    result = client.infer(MODEL, [data], outputs=outputs, **kwargs)
    return result, {name: result.as_numpy(name) for name in ("boxes", "scores", "labels")}


def test_tritonclient_health_and_metadata(live):
    client = triton(live)
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert not client.is_model_ready("pointpillar")
    assert client.get_server_metadata()["extensions"] == ["binary_tensor_data"]
    meta = client.get_model_metadata(MODEL)
    assert meta["inputs"] == [{"name": "points", "datatype": "FP32", "shape": [-1, 4]}]
    assert [o["name"] for o in meta["outputs"]] == ["boxes", "scores", "labels"]


def test_tritonclient_boxes_equal_detect_on_the_real_frames(live, kitti_dir):
    client = triton(live)
    found = 0
    for index, name in enumerate(FRAMES):
        points = load_frame(kitti_dir, name)
        expected = detect_arrays(live, points)
        result, got = triton_infer(client, points, binary=True, request_id=name)
        assert result.get_response()["id"] == name
        assert_same(got, expected)
        found += len(expected["boxes"])
        if index < 2:  # JSON both ways: a 120k-point cloud is 2.5 MB of numbers each way
            assert_same(triton_infer(client, points, binary=False)[1], expected)
    assert found > 0


def test_tritonclient_bad_inputs_are_4xx(live, kitti_dir):
    import tritonclient.http as httpclient
    from tritonclient.utils import InferenceServerException

    client = triton(live)
    points = load_frame(kitti_dir, "000008")[:1000]

    def refused(inputs, model=MODEL) -> str:
        with pytest.raises(InferenceServerException) as error:
            client.infer(model, inputs)
        return error.value.status()

    def points_input(array, datatype="FP32", shape=None):
        data = httpclient.InferInput("points", list(array.shape if shape is None else shape), datatype)
        data.set_data_from_numpy(array, binary_data=True)
        return data

    assert refused([points_input(points.astype(np.float64), "FP64")]) == "400"  # wrong datatype
    assert refused([points_input(points.reshape(-1), shape=[points.size])]) == "400"  # wrong rank
    truncated = points_input(points)
    truncated._raw_data = truncated._raw_data[:-6]  # the body ends 6 bytes early; binary_data_size says all
    assert refused([truncated]) == "400"
    lying = points_input(points)
    lying._parameters["binary_data_size"] = points.nbytes + 400  # claims more than it sends
    assert refused([lying]) == "400"
    assert refused([points_input(points)], model="pointpillar") == "404"
    many = np.zeros((MAX_POINTS + 1, 4), np.float32)
    assert refused([points_input(many)]) == "413"
    assert client.is_server_live() and triton_infer(client, points, binary=True)[1]["boxes"].shape[1] == 7
