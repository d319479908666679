"""Faults at the service's edges: malformed bodies the decoders must refuse (never a 500), a client that
disconnects mid-upload, and start-up refusals of ``tadp serve`` in one line with exit code 2."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np
import onnx
import pytest
from fastapi.testclient import TestClient
from onnx import TensorProto, helper

from tadp.core import cloud_formats
from tadp.runtime.detector import Detector
from tadp.service.app import create_app
from tadp.service.settings import Settings
from cloud_samples import CLOUD, ply_header, valid_files
from support import app_client, running_server


@pytest.fixture(scope="module")
def served(shipped_onnx):
    with app_client(shipped_onnx[0], max_body_bytes=1 << 20, max_points=100_000) as client:
        yield client.app, client


def errors_counted(client, cause: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(f'tadp_errors_total{{cause="{cause}"}}'):
            return float(line.split()[-1])
    return 0.0


def test_the_service_session_returns_memory_after_each_request(served):
    app, _ = served  # TADP_MEMORY_ARENA defaults to off: steady-state memory follows the load (make bench measures it)
    assert app.state.tadp.detector.session.get_session_options().enable_cpu_mem_arena is False
    assert Settings(memory_arena=True).memory_arena is True
    code = ("from tadp.service.memory import return_large_buffers_to_the_os as f\n"
            "assert f(), 'mallopt refused'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr  # glibc here: tadp serve fixes the mmap threshold


def test_openapi_documents_every_registered_format_and_an_optional_body(served):
    _, client = served
    body = client.get("/openapi.json").json()["paths"]["/detect"]["post"]["requestBody"]
    assert body["required"] is False  # an empty body is a cloud of 0 points
    documented = set(body["content"])
    assert documented == {f.media_types[0] for f in cloud_formats.FORMATS} | {"multipart/form-data"}
    for f in cloud_formats.FORMATS:
        assert body["content"][f.media_types[0]]["description"] == f.doc


def test_every_alias_media_type_is_accepted(served):
    _, client = served
    for f in cloud_formats.FORMATS:
        for media_type in f.media_types:
            r = client.post("/detect", content=valid_files()[f.name][0], headers={"Content-Type": media_type})
            assert r.status_code == 200, (media_type, r.text)
            assert r.json()["num_points"] == len(CLOUD)


def test_ply_repeated_property_inside_multipart_is_422(served):
    _, client = served
    data = ply_header(3, properties=("float x", "float y", "float z", "float x")) + CLOUD.tobytes()
    r = client.post("/detect", files={"file": ("cloud.ply", data)})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_cloud"
    assert "declared twice" in r.json()["error"]["message"]


def test_multipart_whose_file_field_is_itself_multipart_is_422(served):
    _, client = served
    inner = (b"--inner\r\nContent-Disposition: form-data; name=\"file\"; filename=\"c.bin\"\r\n\r\n"
             + CLOUD.tobytes() + b"\r\n--inner--\r\n")
    outer = (b"--outer\r\nContent-Disposition: form-data; name=\"file\"; filename=\"cloud.bin\"\r\n"
             b"Content-Type: multipart/mixed; boundary=inner\r\n\r\n" + inner + b"\r\n--outer--\r\n")
    r = client.post("/detect", content=outer, headers={"Content-Type": "multipart/form-data; boundary=outer"})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["code"] == "bad_multipart" and "itself a multipart body" in r.json()["error"]["message"]


def test_a_client_that_disconnects_mid_upload_is_its_own_cause(served):
    app, client = served
    before_internal, before_gone = errors_counted(client, "internal"), errors_counted(client, "client_disconnect")
    messages = [{"type": "http.request", "body": CLOUD.tobytes()[:16], "more_body": True},
                {"type": "http.disconnect"}]
    sent = []

    async def receive():
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": "/detect", "raw_path": b"/detect", "query_string": b"", "root_path": "",
             "headers": [(b"content-type", b"application/octet-stream"), (b"content-length", b"48")],
             "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 8000), "app": app}
    asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 499
    assert errors_counted(client, "client_disconnect") == before_gone + 1
    assert errors_counted(client, "internal") == before_internal
    assert client.post("/detect", content=CLOUD.tobytes(),
                       headers={"Content-Type": "application/octet-stream"}).status_code == 200


def _serve(model: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tadp.cli", "serve", "--onnx", model, "--port", "1", *extra],
                          capture_output=True, text=True, timeout=120)


def _wrong_contract(path) -> None:
    x = helper.make_tensor_value_info("cloud", TensorProto.FLOAT, ["n", 4])
    y = helper.make_tensor_value_info("boxes", TensorProto.FLOAT, ["n", 4])
    graph = helper.make_graph([helper.make_node("Identity", ["cloud"], ["boxes"])], "g", [x], [y])
    # The opset named: onnx's default follows its newest release (1.24: 29), which onnxruntime may not run yet.
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))


def test_serve_refuses_a_bad_model_in_one_line(shipped_onnx, tmp_path):
    good = shipped_onnx[0].read_bytes()
    (tmp_path / "truncated.onnx").write_bytes(good[: len(good) // 3])
    (tmp_path / "random.onnx").write_bytes(np.random.default_rng(0).bytes(4096))
    _wrong_contract(tmp_path / "contract.onnx")
    cases = {
        "missing.onnx": "no such file",
        "truncated.onnx": "cannot load",
        "random.onnx": "cannot load",
        "contract.onnx": "breaks the contract",
    }
    for name, reason in cases.items():
        out = _serve(str(tmp_path / name))
        assert out.returncode == 2, (name, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("tadp serve: ") and reason in lines[0], (name, out.stderr)
        assert str(tmp_path / name) in lines[0] and "Traceback" not in out.stderr
    assert "make export" in _serve(str(tmp_path / "missing.onnx")).stderr
    debug = _serve(str(tmp_path / "random.onnx"), "--debug")
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_serve_refuses_openvino_bf16_on_a_cpu_without_bf16_units(shipped_onnx, monkeypatch):
    """OpenVINO would serve such a request in f32 under the name bf16; ``tadp serve`` refuses it at start in
    OpenVINO's words for this CPU (simulated here by the capabilities it reports), not as a bad model file."""
    from tadp.cli import serve
    from tadp.runtime import openvino_backend

    if not openvino_backend.openvino_available():
        pytest.skip("OpenVINO is not installed (pip install 'tadp[openvino]'; CI installs it)")
    monkeypatch.setattr(openvino_backend, "cpu_capabilities", lambda: ["FP32", "INT8"])
    settings = Settings(model_path=str(shipped_onnx[0]), threads=1, runtime="openvino", precision="bf16")
    with pytest.raises(serve.Refusal) as refusal:
        serve.load_for_serving(settings, explicit_path=True)
    message = str(refusal.value)
    assert "no bf16 units" in message and "FP32, INT8" in message and "Use precision 'f32'" in message
    assert "cannot load" not in message


def test_a_detector_that_fails_inside_a_request_is_a_500_and_the_next_request_works(shipped_onnx):
    detector = Detector(shipped_onnx[0], threads=1)
    calls = {"n": 0}
    real = detector.backend.raw

    def flaky(points):
        calls["n"] += 1
        if calls["n"] == 2:  # the warm-up is call 1
            raise RuntimeError("onnxruntime failed")
        return real(points)

    detector.backend.raw = flaky
    app = create_app(Settings(model_path=str(shipped_onnx[0]), threads=1), detector)
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.post("/detect", content=CLOUD.tobytes(), headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 500 and r.json() == {"error": {"code": "internal", "message": "internal error"}}
        assert errors_counted(client, "internal") == 1
        ok = client.post("/detect", content=CLOUD.tobytes(), headers={"Content-Type": "application/octet-stream"})
        assert ok.status_code == 200


def _metric(base: str, name: str) -> float:
    import httpx

    for line in httpx.get(base + "/metrics", timeout=5).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"no metric {name}")


def test_sigterm_lets_the_request_in_flight_finish_then_refuses_and_exits(shipped_onnx, kitti_dir):
    """A real ``tadp serve``: SIGTERM while a detection runs. That request gets its 200 with the same boxes as
    before, a new connection is refused, and the process exits within the grace period."""
    import signal
    import threading
    import time

    import httpx

    from support import load_frame

    with running_server(shipped_onnx[0], graceful_shutdown_s=60) as (base, process):
        frame = load_frame(kitti_dir, "000005")
        # Eight jittered copies of a full sweep: ~1M points, long enough a request to be caught in flight.
        rng = np.random.default_rng(0)
        cloud = np.concatenate([frame + rng.normal(0, 0.01, frame.shape).astype(np.float32) * [1, 1, 1, 0]
                                for _ in range(8)]).astype(np.float32)
        octet = {"Content-Type": "application/octet-stream"}
        with httpx.Client(timeout=120) as c:
            expected = c.post(base + "/detect", content=cloud.tobytes(), headers=octet)
        assert expected.status_code == 200
        answers = []

        def client():
            with httpx.Client(timeout=120) as c:
                answers.append(c.post(base + "/detect", content=cloud.tobytes(), headers=octet))

        thread = threading.Thread(target=client)
        thread.start()
        deadline = time.time() + 30
        while _metric(base, "tadp_in_flight") < 1:
            assert time.time() < deadline, "the request never started"
            time.sleep(0.01)
        stopped_at = time.time()
        process.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        with pytest.raises(httpx.TransportError):  # no new connection is served once stopping
            httpx.get(base + "/healthz", timeout=5)
        thread.join(timeout=120)
        assert len(answers) == 1 and answers[0].status_code == 200
        assert answers[0].json()["boxes"] == expected.json()["boxes"]
        # uvicorn re-raises the signal once it has shut down, so the exit status is the SIGTERM's own
        assert process.wait(timeout=60) in (0, -signal.SIGTERM)
        assert time.time() - stopped_at < 60



def _trap_model(shipped: str, path) -> None:
    """A file with the contract and the shipped model's metadata whose graph fails inside onnxruntime for a
    cloud of a point count that is not a multiple of 25 (a Reshape to rows of 25 values), and answers no boxes
    otherwise: a real onnxruntime failure on demand, in a real server."""
    meta = {p.key: p.value for p in onnx.load(shipped, load_external_data=False).metadata_props}
    points = helper.make_tensor_value_info("points", TensorProto.FLOAT, ["num_points", 4])
    outputs = [helper.make_tensor_value_info("boxes", TensorProto.FLOAT, ["num_detections", 7]),
               helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["num_detections"]),
               helper.make_tensor_value_info("labels", TensorProto.INT64, ["num_detections"])]
    constants = {"rows": [-1, 25], "axis": [1], "zero": [0], "box": [-1, 7]}
    nodes = [helper.make_node("Constant", [], [k], value=helper.make_tensor(k, TensorProto.INT64, [len(v)], v))
             for k, v in constants.items()]
    nodes += [helper.make_node("Reshape", ["points", "rows"], ["r"]),
              helper.make_node("ReduceSum", ["r", "axis"], ["sums"], keepdims=0),
              helper.make_node("Slice", ["sums", "zero", "zero"], ["scores"]),
              helper.make_node("Reshape", ["scores", "box"], ["boxes"]),
              helper.make_node("Cast", ["scores"], ["labels"], to=TensorProto.INT64)]
    model = helper.make_model(helper.make_graph(nodes, "trap", [points], outputs),
                              opset_imports=[helper.make_opsetid("", 18)])
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


@pytest.fixture(scope="module")
def trap_server(shipped_onnx, tmp_path_factory):
    """A real ``tadp serve`` process serving the trap model; its base URL and process."""
    path = tmp_path_factory.mktemp("trap") / "trap.onnx"
    _trap_model(str(shipped_onnx[0]), path)
    with running_server(path, max_body_bytes=64 << 20) as (base, process):
        yield base, process


def test_onnxruntime_failing_inside_a_request_of_a_real_server_is_a_counted_500(trap_server):
    import httpx

    base, process = trap_server
    octet = {"Content-Type": "application/octet-stream"}
    before = _errors(base, "internal")
    with httpx.Client(base_url=base, timeout=30) as c:
        failed = c.post("/detect", content=np.zeros((10, 4), np.float32).tobytes(), headers=octet)
        assert failed.status_code == 500
        assert failed.json() == {"error": {"code": "internal", "message": "internal error"}}
        assert "Reshape" not in failed.text and "onnx" not in failed.text.lower()
        answered = c.post("/detect", content=np.zeros((25, 4), np.float32).tobytes(), headers=octet)
        assert answered.status_code == 200 and answered.json()["boxes"] == []
    assert _errors(base, "internal") == before + 1
    assert process.poll() is None


def _errors(base: str, cause: str) -> float:
    import httpx

    for line in httpx.get(base + "/metrics", timeout=5).text.splitlines():
        if line.startswith(f'tadp_errors_total{{cause="{cause}"}}'):
            return float(line.split()[-1])
    return 0.0


def test_clients_that_disconnect_mid_upload_leave_no_task_or_memory_behind(trap_server):
    """Raw sockets announce 32 MB, send 4 MB and close, 20 times over (one at a time: more at once would meet the
    concurrency limit), against a real server: each is counted as a client disconnect, nothing stays in flight,
    the resident memory does not grow, and the next request is answered."""
    import socket
    import time
    from urllib.parse import urlparse

    import httpx

    from tadp.bench.service_load import resident_mb

    base, process = trap_server
    url = urlparse(base)
    chunk = b"\0" * (4 << 20)

    def abandon():
        with socket.create_connection((url.hostname, url.port), timeout=10) as s:
            s.sendall(b"POST /detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                      b"Content-Length: 33554432\r\n\r\n" + chunk)

    def abandon_and_wait():
        counted = _errors(base, "client_disconnect")
        abandon()
        deadline = time.time() + 30
        while _errors(base, "client_disconnect") < counted + 1:
            assert time.time() < deadline, "a disconnect was never noticed"
            time.sleep(0.02)

    abandon_and_wait()  # the first one pays for the buffers the service keeps
    rss_before = resident_mb(process.pid)
    for _ in range(20):
        abandon_and_wait()
    assert _metric(base, "tadp_in_flight") == 0
    assert resident_mb(process.pid) - rss_before < 16, (rss_before, resident_mb(process.pid))
    ok = httpx.post(base + "/detect", content=np.zeros((50, 4), np.float32).tobytes(),
                    headers={"Content-Type": "application/octet-stream"}, timeout=30)
    assert ok.status_code == 200
