"""The service under load: a real uvicorn process, 1 / 2 / 4 concurrent clients, latency percentiles,
requests per second and peak resident memory."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["serve_and_load"]


def serve_and_load(onnx_path: str, frame: np.ndarray, threads: int, requests: int) -> dict:
    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, TADP_MODEL_PATH=onnx_path, TADP_PORT=str(port), TADP_THREADS=str(threads),
               TADP_MAX_CONCURRENCY="8", TADP_LOG="warning")
    process = subprocess.Popen([sys.executable, "-m", "tadp.cli", "serve"], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    peak = [0.0]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            try:
                for line in Path(f"/proc/{process.pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        peak[0] = int(line.split()[1]) / 1024
            except OSError:
                pass
            time.sleep(0.2)

    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        else:
            raise RuntimeError("the benchmark server did not become ready")
        threading.Thread(target=watch, daemon=True).start()
        body = frame.tobytes()
        results = {}
        for clients in (1, 2, 4):
            latencies: list[float] = []

            def client():
                with httpx.Client(timeout=300) as c:
                    for _ in range(requests):
                        start = time.perf_counter()
                        r = c.post(base + "/detect", content=body, headers={"Content-Type": "application/octet-stream"})
                        latencies.append((time.perf_counter() - start) * 1e3)
                        assert r.status_code == 200, r.text

            start = time.perf_counter()
            workers = [threading.Thread(target=client) for _ in range(clients)]
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            elapsed = time.perf_counter() - start
            q = np.percentile(latencies, [50, 95, 99])
            results[str(clients)] = {"p50_ms": q[0], "p95_ms": q[1], "p99_ms": q[2],
                                     "requests_per_s": len(latencies) / elapsed}
        results["peak_rss_mb"] = peak[0]
        return results
    finally:
        stop.set()
        process.terminate()
        process.wait(timeout=60)
