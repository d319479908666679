"""Scale-out on Ray (the optional ``ray`` extra; CI installs it): ``tadp serve --ray`` on a cluster started with
``ray start`` bound to 127.0.0.1, against the single-process app, with a model replica killed under load;
``detect-batch`` on Ray Data (its own local cluster) against the local pool."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from support import app_client, free_port, load_frame

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'tadp[ray]'; CI installs it)")

pytestmark = pytest.mark.slow

API_KEY = "ray-test-key"
LIMITS = {"TADP_API_KEY": API_KEY, "TADP_MAX_BODY_BYTES": str(4_000_000), "TADP_MAX_POINTS": "150000",
          "TADP_THREADS": "1"}
REPLICA_PROCESS = "ServeReplica:tadp:tadp-model"  # how Ray names a model replica's process


def replica_pids() -> set[int]:
    """The model replicas' processes on this machine, found as an operator would (by their process title)."""
    pids = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if REPLICA_PROCESS in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.add(int(entry.name))
            except OSError:
                pass
    return pids


def _cluster_token(ray_cli: str, home: Path) -> Path | None:
    """A token for a new cluster, as Ray 2.61+ asks of an operator before ``ray start --head`` (token
    authentication is its default, and ``ray start`` makes no token); None for a Ray without token
    authentication. Made under ``home``, not in the user's ``~/.ray``: the cluster and its clients read it
    through ``RAY_AUTH_TOKEN_PATH``."""
    made = subprocess.run([ray_cli, "get-auth-token", "--generate"], env=dict(os.environ, HOME=str(home)),
                          capture_output=True, text=True, timeout=120)
    if made.returncode != 0 and "No such command" in made.stderr:
        return None
    token = home / ".ray" / "auth_token"
    assert made.returncode == 0 and token.is_file(), f"ray get-auth-token --generate failed:\n{made.stderr[-2000:]}"
    return token


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """An existing Ray cluster, as an operator starts one (a token first where Ray has token authentication,
    then ``ray start --head``), bound to 127.0.0.1; its address and the environment that reaches it (the token's
    path). Stopped at the end of the module.

    ``ray start`` is tried three times on fresh ports: once in a clean-clone CI run it exited 1 for all three
    tests of this module, and started at once when run again by hand. A start that keeps failing fails the tests
    with what Ray printed. (With Ray 2.61 and no token it exited 1 every time: "Token authentication is enabled
    but no authentication token was found".)"""
    env = dict(os.environ)
    ray_cli = str(Path(sys.executable).with_name("ray"))
    token = _cluster_token(ray_cli, tmp_path_factory.mktemp("ray_home"))
    if token is not None:
        env["RAY_AUTH_TOKEN_PATH"] = str(token)
    for attempt in range(3):
        port = free_port()
        started = subprocess.run([ray_cli, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                                  "--num-cpus", str(os.cpu_count()), "--include-dashboard", "false",
                                  "--disable-usage-stats"], env=env, capture_output=True, text=True, timeout=180)
        if started.returncode == 0:
            break
        subprocess.run([ray_cli, "stop", "--force"], env=env, capture_output=True, timeout=180)
    else:
        pytest.fail(f"ray start --head failed 3 times (exit {started.returncode}):\n"
                    f"{started.stdout[-2000:]}\n{started.stderr[-2000:]}")
    try:
        yield f"127.0.0.1:{port}", env
    finally:
        subprocess.run([ray_cli, "stop", "--force"], env=env, capture_output=True, timeout=180)


@pytest.fixture(scope="module")
def ray_service(shipped_onnx, ray_cluster):
    """``tadp serve --ray --replicas 2 --threads 1 --address CLUSTER`` as a real process, its base URL and the
    process; stopped by SIGTERM."""
    from tadp.bench.service_load import wait_until_ready

    address, cluster_env = ray_cluster
    port = free_port()
    env = dict(cluster_env, **LIMITS, TADP_GRACEFUL_SHUTDOWN_S="20")
    process = subprocess.Popen([sys.executable, "-m", "tadp.cli", "serve", "--ray", "--replicas", "2",
                                "--address", address, "--onnx", str(shipped_onnx[0]), "--port", str(port)],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        assert wait_until_ready(base, timeout_s=240), process.stderr.read() if process.poll() is not None else ""
        yield base, process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=90)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=30)


@pytest.fixture(scope="module")
def local_client(shipped_onnx):
    """The single-process app with the same settings: the reference a Ray client must not tell apart."""
    with app_client(shipped_onnx[0], raise_server_exceptions=False, api_key=API_KEY, max_body_bytes=4_000_000,
                    max_points=150_000) as client:
        yield client


def _requests(kitti_dir: Path) -> list[tuple[str, str, dict]]:
    """(name, method + path, httpx keyword arguments): clouds, options and bad input of every kind."""
    key = {"X-API-Key": API_KEY}
    octet = {**key, "Content-Type": "application/octet-stream"}
    frame2, frame8 = load_frame(kitti_dir, "000002"), load_frame(kitti_dir, "000008")
    npy = io.BytesIO()
    np.save(npy, frame8[:30000])
    calib = (kitti_dir / "calib" / "000008.txt").read_text()
    v2_head = json.dumps({"inputs": [{"name": "points", "shape": list(frame8.shape), "datatype": "FP32",
                                      "parameters": {"binary_data_size": frame8.nbytes}}],
                          "parameters": {"binary_data_output": True}}).encode()
    return [
        ("full sweep", "POST /detect", {"content": frame2.tobytes(), "headers": octet}),
        ("FOV sweep, options", "POST /detect?score_threshold=0.2&max_detections=3",
         {"content": frame8.tobytes(), "headers": octet}),
        ("npy", "POST /detect", {"content": npy.getvalue(), "headers": {**key, "Content-Type": "application/x-npy"}}),
        ("multipart with calib", "POST /detect",
         {"files": {"file": ("000008.bin", frame8.tobytes())}, "data": {"calib": calib}, "headers": key}),
        ("empty body", "POST /detect", {"content": b"", "headers": octet}),
        ("no key", "POST /detect",
         {"content": frame8.tobytes(), "headers": {"Content-Type": "application/octet-stream"}}),
        ("wrong media type", "POST /detect", {"content": b"{}", "headers": {**key, "Content-Type": "text/plain"}}),
        ("not whole points", "POST /detect", {"content": frame8.tobytes()[:1000], "headers": octet}),
        ("bad parameter", "POST /detect?nms_iou=2", {"content": frame8.tobytes(), "headers": octet}),
        ("too many points", "POST /detect?point_dim=4",
         {"content": np.zeros((150_001, 4), np.float32).tobytes(), "headers": octet}),
        ("body over the limit", "POST /detect", {"content": b"\0" * 4_000_016, "headers": octet}),
        ("bad calib", "POST /detect", {"files": {"file": ("a.bin", frame8[:100].tobytes())},
                                       "data": {"calib": "P2: 1 2"}, "headers": key}),
        ("model", "GET /v1/model", {"headers": key}),
        ("model without key", "GET /v1/model", {}),
        ("health", "GET /healthz", {}),
        ("ready", "GET /readyz", {}),
        ("unknown path", "GET /nowhere", {}),
        # The Open Inference Protocol's routes are the same app's.
        ("V2 server", "GET /v2", {}),
        ("V2 model", "GET /v2/models/tadp_lite_kitti_car", {"headers": key}),
        ("V2 binary infer", "POST /v2/models/tadp_lite_kitti_car/infer",
         {"content": v2_head + frame8.tobytes(), "headers": {**key, "Inference-Header-Content-Length": str(len(v2_head))}}),
        ("V2 JSON infer", "POST /v2/models/tadp_lite_kitti_car/versions/1/infer",
         {"json": {"id": "7", "inputs": [{"name": "points", "shape": [2000, 4], "datatype": "FP32",
                                          "data": frame8[:2000].reshape(-1).tolist()}]}, "headers": key}),
        ("V2 unknown model", "POST /v2/models/second/infer", {"json": {"inputs": []}, "headers": key}),
        ("V2 wrong datatype", "POST /v2/models/tadp_lite_kitti_car/infer",
         {"json": {"inputs": [{"name": "points", "shape": [1, 4], "datatype": "INT32", "data": [1, 2, 3, 4]}]},
          "headers": key}),
        ("V2 without key", "GET /v2/models/tadp_lite_kitti_car", {}),
    ]


def _comparable(response) -> tuple[int, object]:
    if not response.headers.get("content-type", "").startswith("application/json"):
        return response.status_code, response.content
    body = response.json()
    if isinstance(body, dict):
        body.pop("timing_ms", None)
    return response.status_code, body


def test_the_ray_service_answers_as_the_single_process_service(ray_service, local_client, kitti_dir):
    import httpx

    base, _ = ray_service
    seen = set()
    with httpx.Client(base_url=base, timeout=120) as remote:
        for name, target, kwargs in _requests(kitti_dir):
            method, path = target.split(" ")
            ours, theirs = _comparable(remote.request(method, path, **kwargs)), \
                _comparable(local_client.request(method, path, **kwargs))
            assert ours == theirs, name
            seen.add(ours[0])
        assert {200, 400, 401, 404, 413, 415, 422} <= seen
        found = remote.post("/detect", content=load_frame(kitti_dir, "000008").tobytes(),
                            headers={"X-API-Key": API_KEY, "Content-Type": "application/octet-stream"}).json()
        assert found["boxes"], "the shipped model finds boxes on 000008: the comparison above is not of empties"
        metrics = remote.get("/metrics").text
    assert 'tadp_requests_total{path="/detect",status="200"}' in metrics
    assert 'tadp_errors_total{cause="unauthorized"}' in metrics


def test_a_killed_replica_is_replaced_and_only_its_requests_in_flight_fail(ray_service, kitti_dir):
    """Four clients post real sweeps without pause; one model replica is SIGKILLed. Every request ends in the
    expected boxes (a failed one is a JSON 503 ``replica_unavailable`` and succeeds when retried), no more
    requests fail than were in flight, and Serve brings the replica count back to two with a new process."""
    import httpx

    base, _ = ray_service
    octet = {"X-API-Key": API_KEY, "Content-Type": "application/octet-stream"}
    clouds = [load_frame(kitti_dir, f).tobytes() for f in ("000002", "000008")]
    with httpx.Client(base_url=base, timeout=120) as c:
        expected = [c.post("/detect", content=cloud, headers=octet).json()["boxes"] for cloud in clouds]
    before = replica_pids()
    assert len(before) == 2, before
    stop, killed = threading.Event(), threading.Event()
    outcomes, failures, lock = [], [], threading.Lock()

    def client(index: int):
        with httpx.Client(base_url=base, timeout=120) as c:
            n = index
            while not stop.is_set():
                which = n % 2
                for attempt in range(5):
                    r = c.post("/detect", content=clouds[which], headers=octet)
                    if r.status_code < 500:
                        break
                    with lock:
                        failures.append((r.status_code, r.headers.get("content-type"), r.text))
                    time.sleep(float(r.headers.get("retry-after", "1")))
                with lock:
                    outcomes.append((which, r.status_code, r.json().get("boxes"), killed.is_set()))
                n += 1

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    try:
        time.sleep(3)
        victim = min(before)
        os.kill(victim, signal.SIGKILL)
        killed.set()
        deadline = time.time() + 120
        while not (len(replica_pids() - before) == 1 and len(replica_pids()) == 2):
            assert time.time() < deadline, f"no replacement replica: {replica_pids()} (killed {victim})"
            time.sleep(0.5)
        replaced_at = len(outcomes)
        while len(outcomes) < replaced_at + 8:  # the replacement in service: more requests answered
            assert time.time() < deadline, "requests stalled after the replacement"
            time.sleep(0.2)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=180)
    assert all(status == 200 and boxes == expected[which] for which, status, boxes, _ in outcomes), \
        [o[:2] for o in outcomes if o[1] != 200]
    assert sum(1 for *_, after in outcomes if after) >= 8
    assert len(failures) <= len(threads), failures  # at most one request in flight per client
    for status, content_type, text in failures:
        assert status == 503 and content_type == "application/json", (status, text)
        assert json.loads(text)["error"]["code"] == "replica_unavailable"
    print(f"replica {victim} killed under load: {len(outcomes)} requests answered, {len(failures)} retried")


def test_sigterm_removes_the_service_and_leaves_the_existing_cluster_running(ray_service, ray_cluster):
    import httpx

    base, process = ray_service
    assert httpx.get(base + "/readyz", timeout=10).status_code == 200
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=90) == 0
    deadline = time.time() + 30
    while replica_pids():
        assert time.time() < deadline, "replicas outlived the service"
        time.sleep(0.5)
    with pytest.raises(httpx.HTTPError):  # the application is gone (the cluster's proxy may still answer 404)
        r = httpx.get(base + "/healthz", timeout=5)
        r.raise_for_status()
    address, env = ray_cluster
    status = subprocess.run([str(Path(sys.executable).with_name("ray")), "status", "--address", address], env=env,
                            capture_output=True, text=True, timeout=60)
    assert status.returncode == 0, status.stderr[-2000:]  # someone else's cluster stays up


def test_serve_ray_refuses_more_replicas_than_the_cluster_has_cpus(shipped_onnx):
    """Without --address, a new local cluster of this machine's CPUs (not the one running beside it), started
    and stopped by the command itself."""
    out = subprocess.run([sys.executable, "-m", "tadp.cli", "serve", "--ray", "--replicas", str(os.cpu_count() + 1),
                          "--threads", "1", "--onnx", str(shipped_onnx[0]), "--port", str(free_port())],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 2, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("tadp serve: ") and "reserve" in last and "CPUs" in last, out.stderr[-2000:]


def test_scale_out_options_are_checked():
    from tadp.service.ray_serve import ScaleOut

    assert ScaleOut(replicas=3).deployment_options() == {"num_replicas": 3}
    auto = ScaleOut(min_replicas=1, max_replicas=4).deployment_options()["autoscaling_config"]
    assert (auto["min_replicas"], auto["max_replicas"], auto["initial_replicas"]) == (1, 4, 1)
    for bad in ({"replicas": 0}, {"min_replicas": 2}, {"min_replicas": 3, "max_replicas": 2},
                {"min_replicas": 0, "max_replicas": 2}):
        with pytest.raises(ValueError):
            ScaleOut(**bad)


def test_detect_batch_on_ray_data_equals_the_local_pool(shipped_onnx, kitti_dir, tmp_path):
    from tadp.runtime.batch import BatchOptions, LocalRunner, detect_batch
    from tadp.runtime.ray_batch import RayDataRunner

    clouds = tmp_path / "clouds"
    clouds.mkdir()
    for frame in ("000002", "000005", "000008"):
        (clouds / f"{frame}.bin").write_bytes((kitti_dir / "velodyne" / f"{frame}.bin").read_bytes())
    (clouds / "broken.bin").write_bytes(b"\0" * 1001)
    options = BatchOptions(model_path=str(shipped_onnx[0]), threads=1, calib_dir=str(kitti_dir / "calib"))
    options_json = BatchOptions(model_path=str(shipped_onnx[0]), threads=1)
    local = detect_batch(clouds, tmp_path / "local", options_json, LocalRunner(1))
    # The first run starts (and stops) its own local cluster; the later ones use the session opened here.
    on_ray = detect_batch(clouds, tmp_path / "ray", options, RayDataRunner(2))
    assert not ray.is_initialized()
    assert (on_ray.engine, on_ray.files, on_ray.done, on_ray.failed) == ("ray", 4, 3, 1)
    assert on_ray.errors[0]["error"] == "CloudFormatError" and on_ray.errors[0]["file"].endswith("broken.bin")
    for frame in ("000002", "000005", "000008"):
        ours = json.loads((tmp_path / "ray" / "json" / f"{frame}.json").read_text())
        theirs = json.loads((tmp_path / "local" / "json" / f"{frame}.json").read_text())
        assert ours["boxes"] == theirs["boxes"] and ours["num_points"] == theirs["num_points"]
        assert (tmp_path / "ray" / "label_2" / f"{frame}.txt").is_file()
    assert local.done == 3
    # Resumable: only the deleted result is detected again, the failure retried.
    (tmp_path / "ray" / "json" / "000005.json").unlink()
    ray.init(address="local", include_dashboard=False, log_to_driver=False)
    try:
        again = detect_batch(clouds, tmp_path / "ray", options, RayDataRunner(1))
        assert (again.done, again.skipped, again.failed) == (1, 2, 1)
        with pytest.raises(ValueError, match="reserve"):
            detect_batch(clouds, tmp_path / "ray", options, RayDataRunner((os.cpu_count() or 1) + 1), overwrite=True)
        assert ray.is_initialized()  # the caller's session is left open
    finally:
        ray.shutdown()
