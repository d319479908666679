"""The service under load: a real uvicorn process, 1 / 2 / 4 concurrent clients, latency percentiles,
requests per second and peak resident memory."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["serve_and_load", "compare_services", "wait_until_ready", "resident_mb"]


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


def _post_all(base: str, bodies: list[bytes], clients: int) -> list[float]:
    """``clients`` threads post their share of ``bodies``; latencies in ms."""
    import httpx

    latencies: list[float] = []

    def client(share):
        with httpx.Client(timeout=300) as c:
            for body in share:
                start = time.perf_counter()
                r = c.post(base + "/detect", content=body, headers={"Content-Type": "application/octet-stream"})
                latencies.append((time.perf_counter() - start) * 1e3)
                assert r.status_code == 200, r.text

    workers = [threading.Thread(target=client, args=(bodies[i::clients],)) for i in range(clients)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    return latencies


@contextmanager
def _running_service(onnx_path: str, threads: int, arguments: list[str] = ()):
    """A ``tadp serve [arguments]`` process on a free loopback port, ready: (base URL, process); stopped after."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, TADP_MODEL_PATH=onnx_path, TADP_PORT=str(port), TADP_THREADS=str(threads),
               TADP_MAX_CONCURRENCY="8", TADP_LOG="warning")
    process = subprocess.Popen([sys.executable, "-m", "tadp.cli", "serve", *arguments], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        if not wait_until_ready(base, timeout_s=240):
            raise RuntimeError(f"tadp serve {' '.join(arguments)} did not become ready")
        yield base, process
    finally:
        process.terminate()
        process.wait(timeout=120)


def serve_and_load(onnx_path: str, frame: np.ndarray, threads: int, requests: int,
                   mixed: list[np.ndarray] = (), mixed_rounds: int = 3) -> dict:
    """Latency at 1 / 2 / 4 clients posting ``frame`` ``requests`` times each, and the peak RSS; then, if
    ``mixed`` clouds are given, ``mixed_rounds`` rounds of 4 clients posting each of them 4 times, with the
    resident memory after each round (the steady state of a service under mixed cloud sizes)."""
    with _running_service(onnx_path, threads) as (base, process):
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
                     rounds: int = 6) -> dict:
    """Requests/s and p50 latency at 1 and 4 clients, posting every cloud ``rounds`` times, for each named
    ``tadp serve`` set-up (extra arguments, threads): e.g. ``{"ray 2 x 1": (["--ray", "--replicas", "2"], 1)}``.
    Each server is started, warmed up with 8 requests, measured and stopped in turn."""
    bodies = [cloud.tobytes() for cloud in clouds] * rounds
    results = {}
    for name, (arguments, threads) in setups.items():
        with _running_service(onnx_path, threads, arguments) as (base, _):
            _post_all(base, bodies[:8], 4)
            row = {}
            for clients in (1, 4):
                start = time.perf_counter()
                latencies = _post_all(base, bodies, clients)
                row[str(clients)] = {"requests_per_s": len(latencies) / (time.perf_counter() - start),
                                     "p50_ms": float(np.percentile(latencies, 50))}
            results[name] = row
    return results
