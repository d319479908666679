"""The HTTP service: every body format, every bad input (each followed by a health check and a valid frame),
limits, API key, and a real uvicorn process under concurrent load."""

from __future__ import annotations

import gzip
import io
import json
import struct
import threading
import time

import numpy as np
import pytest

from tadp.bench.service_load import resident_mb
from tadp.service.settings import Settings
from cloud_samples import lzf_literals, pcd_header
from support import app_client, load_frame, running_server

OCTET = {"Content-Type": "application/octet-stream"}


@pytest.fixture(scope="module")
def frame(kitti_dir):
    return load_frame(kitti_dir, "000008")


@pytest.fixture(scope="module")
def client(shipped_onnx):
    with app_client(shipped_onnx[0], max_body_bytes=8 * 1024 * 1024, max_points=400_000) as c:
        yield c


def still_serving(client, frame):
    assert client.get("/healthz").status_code == 200
    r = client.post("/detect", content=frame.tobytes(), headers=OCTET)
    assert r.status_code == 200, r.text
    return r.json()


def assert_error(response, status, code=None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["message"]
    if code:
        assert body["error"]["code"] == code
    text = json.dumps(body)
    assert "Traceback" not in text and "/work" not in text and ".py" not in text and "/tmp" not in text


def pcd(fields="x y z intensity", size="4 4 4 4", type_="F F F F", count="1 1 1 1", width=None, points=None,
        data="binary", body=b"", n=0):
    return pcd_header(fields, size, type_, count, width, points, data, n) + body


def test_health_ready_model_metrics_and_openapi(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    info = client.get("/v1/model").json()
    assert info["metadata"]["tadp.preset"] == "tadp_lite_kitti_car" and len(info["sha256"]) == 64
    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/detect"]["post"]["requestBody"]["content"]
    assert {"application/octet-stream", "application/x-npy", "application/x-pcd", "application/x-ply",
            "multipart/form-data"} <= set(content)
    assert {"413", "415", "422", "503"} <= set(spec["paths"]["/detect"]["post"]["responses"])
    metrics = client.get("/metrics").text
    assert "tadp_requests_total" in metrics and "tadp_request_seconds" in metrics


def test_metrics_are_labelled_by_route_and_the_concurrency_limit_spares_health(shipped_onnx, frame):
    with app_client(shipped_onnx[0], max_concurrency=2) as c:
        state = c.app.state.tadp
        assert c.post("/detect", content=frame[:2000].tobytes(), headers=OCTET).status_code == 200
        assert c.post("/detect", content=b"x", headers={"Content-Type": "text/plain"}).status_code == 415
        assert c.get("/nowhere").status_code == 404
        state.in_flight = 2  # as if two detections were running
        busy = c.post("/detect", content=frame[:2000].tobytes(), headers=OCTET)
        assert_error(busy, 503, "busy")
        assert busy.headers["retry-after"] == "1"
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        state.in_flight = 0
        lines = {line.rsplit(" ", 1)[0]: float(line.rsplit(" ", 1)[1])
                 for line in c.get("/metrics").text.splitlines() if line.startswith("tadp_requests_total")}
    assert lines == {'tadp_requests_total{path="/detect",status="200"}': 1.0,
                     'tadp_requests_total{path="/detect",status="415"}': 1.0,
                     'tadp_requests_total{path="/detect",status="503"}': 1.0,
                     'tadp_requests_total{path="other",status="404"}': 1.0,
                     'tadp_requests_total{path="/healthz",status="200"}': 1.0,
                     'tadp_requests_total{path="/readyz",status="200"}': 1.0}


def test_every_format_gives_the_same_boxes(client, frame):
    reference = still_serving(client, frame)
    assert reference["num_points"] == len(frame) and set(reference["timing_ms"]) == {"decode", "inference", "nms"}
    five = np.concatenate([frame, np.zeros((len(frame), 1), np.float32)], axis=1)
    npy = io.BytesIO()
    np.save(npy, frame.astype(np.float64))
    n = len(frame)
    fields = frame.T.astype("<f4")
    ply_binary = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
                  f"property float z\nproperty float intensity\nend_header\n").encode() + frame.astype("<f4").tobytes()
    ascii_rows = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in frame) + "\n"
    ply_ascii = (f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
                 f"property float intensity\nend_header\n" + ascii_rows).encode()
    compressed = lzf_literals(fields.tobytes())
    bodies = [
        (five.tobytes(), {"Content-Type": "application/octet-stream"}, {"point_dim": 5}),
        (npy.getvalue(), {"Content-Type": "application/x-npy"}, {}),
        (pcd(body=frame.astype("<f4").tobytes(), n=n), {"Content-Type": "application/x-pcd"}, {}),
        (pcd(data="ascii", body=ascii_rows.encode(), n=n), {"Content-Type": "application/x-pcd"}, {}),
        (pcd(data="binary_compressed", body=struct.pack("<II", len(compressed), len(fields.tobytes())) + compressed,
             n=n), {"Content-Type": "application/x-pcd"}, {}),
        (ply_binary, {"Content-Type": "application/x-ply"}, {}),
        (ply_ascii, {"Content-Type": "application/x-ply"}, {}),
        (gzip.compress(frame.tobytes()), {"Content-Type": "application/octet-stream", "Content-Encoding": "gzip"}, {}),
    ]
    for body, headers, params in bodies:
        r = client.post("/detect", content=body, headers=headers, params=params)
        assert r.status_code == 200, (headers, r.text)
        got = r.json()
        assert got["num_points"] == n
        assert [b["label"] for b in got["boxes"]] == [b["label"] for b in reference["boxes"]]
        for a, b in zip(got["boxes"], reference["boxes"]):
            assert a["score"] == pytest.approx(b["score"], abs=1e-4)
    r = client.post("/detect", files={"file": ("cloud.bin", frame.tobytes())})
    assert r.status_code == 200 and r.json()["num_points"] == n


def test_kitti_labels_with_a_calibration(client, frame, kitti_dir):
    calib = (kitti_dir / "calib" / "000008.txt").read_text()
    r = client.post("/detect", files={"file": ("cloud.bin", frame.tobytes()), "calib": (None, calib)})
    assert r.status_code == 200, r.text
    labels = r.json()["kitti_labels"]
    assert labels is not None and all(len(line.split()) == 16 for line in labels.splitlines())


@pytest.mark.parametrize("case", [
    "length not a multiple", "point_dim 3", "point_dim absurd", "bad score_threshold", "npy object dtype",
    "npy pickle", "npy declares terabytes", "npz", "unknown media type", "pcd field lists differ",
    "pcd points != width x height", "pcd without xyz", "pcd body too short", "pcd compressed size mismatch",
    "ply body too short", "gzip bomb", "body over the byte limit", "declared length over the limit",
    "more points than the limit", "multipart without file", "multipart npz", "truncated gzip"])
def test_bad_input_is_refused_clearly(client, frame, case):
    big = 8 * 1024 * 1024
    cases = {
        "length not a multiple": (b"\0" * 18, OCTET, {}, 422),
        "point_dim 3": (frame.tobytes(), OCTET, {"point_dim": 3}, 422),
        "point_dim absurd": (frame.tobytes(), OCTET, {"point_dim": 100000}, 422),
        "bad score_threshold": (frame.tobytes(), OCTET, {"score_threshold": "lots"}, 422),
        "npy object dtype": (b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (3, 4), }"
                             .ljust(128, b" ") + b"\n", {"Content-Type": "application/x-npy"}, {}, 422),
        "npy pickle": (b"\x80\x04\x95" + b"\0" * 50, {"Content-Type": "application/x-npy"}, {}, 422),
        "npy declares terabytes": (b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, "
                                   b"'shape': (100000000000, 4), }".ljust(128, b" ")[:127] + b"\n",
                                   {"Content-Type": "application/x-npy"}, {}, 413),
        "npz": (b"PK\x03\x04" + b"\0" * 40, {"Content-Type": "application/x-npy"}, {}, 415),
        "unknown media type": (frame.tobytes(), {"Content-Type": "image/png"}, {}, 415),
        "pcd field lists differ": (pcd(size="4 4 4", n=1, body=b"\0" * 16), {"Content-Type": "application/x-pcd"},
                                   {}, 422),
        "pcd points != width x height": (pcd(width=5, points=7, body=b"\0" * 112),
                                         {"Content-Type": "application/x-pcd"}, {}, 422),
        "pcd without xyz": (pcd(fields="a b c d", n=1, body=b"\0" * 16), {"Content-Type": "application/x-pcd"}, {},
                            422),
        "pcd body too short": (pcd(n=1000, body=b"\0" * 100), {"Content-Type": "application/x-pcd"}, {}, 422),
        "pcd compressed size mismatch": (pcd(data="binary_compressed", n=390_000,
                                          body=struct.pack("<II", 10, 390_000 * 16 * 2) + b"\0" * 10),
                                      {"Content-Type": "application/x-pcd"}, {}, 422),
        "ply body too short": (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n"
                               b"property float y\nproperty float z\nend_header\n" + b"\0" * 12,
                               {"Content-Type": "application/x-ply"}, {}, 422),
        "gzip bomb": (gzip.compress(b"\0" * (big + 4096)), {**OCTET, "Content-Encoding": "gzip"}, {}, 413),
        "body over the byte limit": (b"\0" * (big + 16), OCTET, {}, 413),
        "declared length over the limit": (b"\0" * 16, {**OCTET, "Content-Length": str(big * 4)}, {}, 413),
        "more points than the limit": (np.zeros((400_001, 4), np.float32).tobytes(), OCTET, {}, 413),
        "multipart without file": (None, None, {}, 422),
        "multipart npz": ("npz", None, {}, 415),
        "truncated gzip": (gzip.compress(frame.tobytes())[:1000], {**OCTET, "Content-Encoding": "gzip"}, {}, 400),
    }
    body, headers, params, status = cases[case]
    if case.startswith("multipart"):
        files = {"file": ("cloud.npz", b"PK\x03\x04")} if body == "npz" else {"calib": (None, "x")}
        response = client.post("/detect", files=files)
    else:
        response = client.post("/detect", content=body, headers=headers, params=params)
    assert_error(response, status)
    still_serving(client, frame)


def test_pcd_that_inflates_past_the_byte_limit_is_413(shipped_onnx, frame):
    n = 300_000  # 300k points x 16 B = 4.8 MB once inflated, over the 4 MiB limit; the body itself is tiny
    body = pcd(data="binary_compressed", n=n, body=struct.pack("<II", 10, n * 16) + b"\0" * 10)
    with app_client(shipped_onnx[0], max_body_bytes=4 << 20, max_points=10_000_000) as c:
        assert_error(c.post("/detect", content=body, headers={"Content-Type": "application/x-pcd"}), 413,
                     "cloud_too_large")
        still_serving(c, frame)


def test_empty_nonfinite_and_out_of_range(client, frame):
    r = client.post("/detect", content=b"", headers=OCTET)
    assert r.status_code == 200 and r.json()["boxes"] == [] and r.json()["num_points"] == 0
    bad = frame.copy()
    bad[::10, 0] = np.nan
    bad[1::10, 2] = np.inf
    r = client.post("/detect", content=bad.tobytes(), headers=OCTET)
    assert r.status_code == 200 and r.json()["num_points_dropped"] == len(frame[::10]) + len(frame[1::10])
    far = np.full((1000, 4), 1e30, np.float32)
    r = client.post("/detect", content=far.tobytes(), headers=OCTET)
    assert r.status_code == 200 and r.json()["boxes"] == []
    outside = np.tile(np.array([[-20.0, 0, 0, 0.5]], np.float32), (500, 1))
    assert client.post("/detect", content=outside.tobytes(), headers=OCTET).json()["boxes"] == []
    still_serving(client, frame)


def test_api_key(shipped_onnx, frame):
    with app_client(shipped_onnx[0], api_key="s3cret") as c:
        assert_error(c.post("/detect", content=frame.tobytes(), headers=OCTET), 401, "unauthorized")
        assert_error(c.get("/v1/model", headers={"X-API-Key": "wrong"}), 401)
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/metrics").status_code == 200
        ok = c.post("/detect", content=frame.tobytes(), headers={**OCTET, "X-API-Key": "s3cret"})
        assert ok.status_code == 200


@pytest.fixture(scope="module")
def server(shipped_onnx):
    with running_server(shipped_onnx[0], threads=2, max_concurrency=4) as (base, process):
        yield base, process


def test_concurrent_clients_match_sequential(server, kitti_dir):
    import httpx

    base, _ = server
    frames = [load_frame(kitti_dir, f) for f in ("000008", "000003", "000004", "000001")]
    with httpx.Client(timeout=120) as c:
        sequential = [c.post(base + "/detect", content=f.tobytes(), headers=OCTET).json()["boxes"] for f in frames]
    results, statuses = {}, []

    def worker(i):
        with httpx.Client(timeout=300) as c:
            for attempt in range(60):
                r = c.post(base + "/detect", content=frames[i % 4].tobytes(), headers=OCTET)
                statuses.append(r.status_code)
                if r.status_code == 503:
                    assert r.headers.get("retry-after") == "1"
                    time.sleep(0.2)
                    continue
                results[i] = r.json()["boxes"]
                return

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(s in (200, 503) for s in statuses), statuses
    assert 503 in statuses  # 16 clients against a limit of 4
    assert len(results) == 16
    for i, boxes in results.items():
        assert boxes == sequential[i % 4]


def test_memory_stays_flat(server, kitti_dir):
    import httpx

    base, process = server
    frame = load_frame(kitti_dir, "000008")
    rng = np.random.default_rng(0)
    with httpx.Client(timeout=120) as c:
        for _ in range(20):  # warm the allocator
            c.post(base + "/detect", content=frame.tobytes(), headers=OCTET)
        before = resident_mb(process.pid)
        for i in range(200):
            if i % 5 == 4:
                r = c.post(base + "/detect", content=b"\0" * 18, headers=OCTET)  # rejected
                assert r.status_code == 422
                continue
            cloud = frame[rng.choice(len(frame), int(rng.integers(1, len(frame))), replace=False)]
            assert c.post(base + "/detect", content=cloud.tobytes(), headers=OCTET).status_code == 200
        after = resident_mb(process.pid)
    print(f"resident memory {before:.0f} MB -> {after:.0f} MB over 200 requests")
    assert after - before < 50


def test_openvino_runtime_serves_the_same_contract(shipped_onnx, frame, client):
    """TADP_RUNTIME=openvino: the same endpoints and boxes as onnxruntime (f32), the runtime named in /v1/model;
    a precision the runtime lacks is a settings error."""
    from tadp.runtime.openvino_backend import openvino_available

    with pytest.raises(ValueError, match="needs runtime openvino"):
        Settings(model_path=str(shipped_onnx[0]), runtime="onnxruntime", precision="bf16")
    info = client.get("/v1/model").json()
    assert info["runtime"] == "onnxruntime" and info["precision"] == "f32" and info["file_precision"] == "f32"
    if not openvino_available():
        pytest.skip("OpenVINO is not installed (pip install 'tadp[openvino]'; CI installs it)")
    reference = still_serving(client, frame)
    with app_client(shipped_onnx[0], runtime="openvino", precision="f32") as openvino:
        info = openvino.get("/v1/model").json()
        assert info["runtime"] == "openvino" and info["precision"] == "f32"
        served = still_serving(openvino, frame)
        assert len(served["boxes"]) == len(reference["boxes"])
        for a, b in zip(served["boxes"], reference["boxes"]):
            assert a["label"] == b["label"] and abs(a["score"] - b["score"]) < 5e-4
            assert max(abs(a[k] - b[k]) for k in ("x", "y", "z", "l", "w", "h")) < 1e-3
        assert_error(openvino.post("/detect", content=b"\x00" * 5, headers=OCTET), 422, "bad_cloud")
