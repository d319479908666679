"""The service under load: a real uvicorn process, 1 / 2 / 4 concurrent clients, latency percentiles,
requests per second and peak resident memory."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["serve_and_load", "compare_services", "running_service", "request_for", "free_port", "wait_until_ready",
           "resident_mb", "PROTOCOLS"]


def wait_until_ready(base: str, timeout_s: float = 120) -> bool:
    """Poll ``GET /readyz`` until it answers 200 (True) or ``timeout_s`` passes (False)."""
    import httpx

    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    return False


def resident_mb(pid: int, field: str = "VmRSS") -> float:
    """A process's resident memory (``VmRSS``) or its peak (``VmHWM``), in MB, from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} for process {pid}")


# How a cloud is posted: POST /detect with the raw float32 body, or the Open Inference Protocol's infer with the
# binary tensor extension both ways (what tritonclient sends with binary_data=True).
PROTOCOLS = ("detect", "v2")


def request_for(protocol: str, cloud: np.ndarray, model: str) -> tuple[str, bytes, dict]:
    """``(path, body, headers)`` posting ``cloud`` by ``protocol`` (:data:`PROTOCOLS`) to ``model``."""
    if protocol == "detect":
        return "/detect", cloud.tobytes(), {"Content-Type": "application/octet-stream"}
    head = json.dumps({"inputs": [{"name": "points", "shape": list(cloud.shape), "datatype": "FP32",
                                   "parameters": {"binary_data_size": cloud.nbytes}}],
                       "parameters": {"binary_data_output": True}}).encode()
    return (f"/v2/models/{model}/infer", head + cloud.astype("<f4").tobytes(),
            {"Content-Type": "application/octet-stream", "Inference-Header-Content-Length": str(len(head))})


def _post_all(base: str, bodies: list, clients: int) -> list[float]:
    """``clients`` threads post their share of ``bodies`` (raw /detect bodies, or ``(path, body, headers)``);
    latencies in ms."""
    import httpx

    latencies: list[float] = []

    def client(share):
        with httpx.Client(timeout=300) as c:
            for body in share:
                path, content, headers = (("/detect", body, {"Content-Type": "application/octet-stream"})
                                          if isinstance(body, bytes) else body)
                start = time.perf_counter()
                r = c.post(base + path, content=content, headers=headers)
                latencies.append((time.perf_counter() - start) * 1e3)
                assert r.status_code == 200, r.text

    workers = [threading.Thread(target=client, args=(bodies[i::clients],)) for i in range(clients)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    return latencies


def free_port() -> int:
    """A loopback TCP port nobody listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running_service(onnx_path: str, threads: int = 1, arguments: tuple[str, ...] = (), **settings):
    """A ``tadp serve [arguments]`` process on a free loopback port, ready: ``(base URL, process)``; stopped after
    (a process that already exited is left as it is). ``settings``: ``TADP_*`` variables (``max_points=1000`` sets
    ``TADP_MAX_POINTS``). A server that does not come up raises RuntimeError with the end of its output."""
    import tempfile

    port = free_port()
    env = dict(os.environ)
    env.update({"TADP_MODEL_PATH": str(onnx_path), "TADP_PORT": str(port), "TADP_THREADS": str(threads),
                "TADP_LOG": "warning"})
    env.update({f"TADP_{k.upper()}": str(v) for k, v in settings.items()})
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen([sys.executable, "-m", "tadp.cli", "serve", *arguments], env=env, stdout=log,
                                   stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{port}"
        try:
            if not wait_until_ready(base, timeout_s=240):
                log.seek(0)
                raise RuntimeError(f"tadp serve {' '.join(arguments)} did not become ready: "
                                   + log.read().decode(errors="replace")[-2000:])
            yield base, process
        finally:
            if process.poll() is None:
                process.terminate()
            process.wait(timeout=120)


def serve_and_load(onnx_path: str, frame: np.ndarray, threads: int, requests: int,
                   mixed: list[np.ndarray] = (), mixed_rounds: int = 3) -> dict:
    """Latency at 1 / 2 / 4 clients posting ``frame`` ``requests`` times each, and the peak RSS; then, if
    ``mixed`` clouds are given, ``mixed_rounds`` rounds of 4 clients posting each of them 4 times, with the
    resident memory after each round (the steady state of a service under mixed cloud sizes)."""
    with running_service(onnx_path, threads, max_concurrency=8) as (base, process):
        results = {}
        for clients in (1, 2, 4):
            start = time.perf_counter()
            latencies = _post_all(base, [frame.tobytes()] * (requests * clients), clients)
            elapsed = time.perf_counter() - start
            q = np.percentile(latencies, [50, 95, 99])
            results[str(clients)] = {"p50_ms": q[0], "p95_ms": q[1], "p99_ms": q[2],
                                     "requests_per_s": len(latencies) / elapsed}
        if len(mixed):
            bodies = [cloud.tobytes() for cloud in mixed] * 4
            results["mixed_requests_per_round"] = len(bodies)
            results["mixed_rss_mb"] = []
            for _ in range(mixed_rounds):
                _post_all(base, bodies, 4)
                results["mixed_rss_mb"].append(resident_mb(process.pid))
        results["peak_rss_mb"] = resident_mb(process.pid, "VmHWM")
        return results


def compare_services(onnx_path: str, clouds: list[np.ndarray], setups: dict[str, tuple[list[str], int]],
                     rounds: int = 6, protocols: tuple[str, ...] = ("detect",)) -> dict:
    """Requests/s and p50 latency at 1 and 4 clients, posting every cloud ``rounds`` times, for each named
    ``tadp serve`` set-up (extra arguments, threads): e.g. ``{"ray 2 x 1": (["--ray", "--replicas", "2"], 1)}``,
    and each of ``protocols`` (:data:`PROTOCOLS`) on the same server, alternated round by round so that a slow
    spell of the host weighs on both alike. Each server is started, warmed up with 8 requests of each protocol,
    measured and stopped in turn. Results are keyed ``name`` (``name, v2`` for the Open Inference Protocol)."""
    import httpx

    results = {}
    for name, (arguments, threads) in setups.items():
        with running_service(onnx_path, threads, tuple(arguments), max_concurrency=8) as (base, _):
            model = httpx.get(base + "/v1/model", timeout=30).json()["metadata"]["tadp.preset"]
            requests = {p: [request_for(p, cloud, model) for cloud in clouds] for p in protocols}
            for protocol in protocols:
                _post_all(base, (requests[protocol] * 8)[:8], 4)
            latencies = {(p, c): [] for p in protocols for c in (1, 4)}
            seconds = {(p, c): 0.0 for p in protocols for c in (1, 4)}
            for _ in range(rounds):
                for clients in (1, 4):
                    for protocol in protocols:
                        start = time.perf_counter()
                        latencies[protocol, clients] += _post_all(base, requests[protocol], clients)
                        seconds[protocol, clients] += time.perf_counter() - start
            for protocol in protocols:
                results[name if protocol == "detect" else f"{name}, {protocol}"] = {
                    str(c): {"requests": len(latencies[protocol, c]),
                             "requests_per_s": len(latencies[protocol, c]) / seconds[protocol, c],
                             "p50_ms": float(np.percentile(latencies[protocol, c], 50))} for c in (1, 4)}
    return results
