"""A soak of a real ``tadp serve`` process: mixed real frames, bad bodies and slow clients at a fixed concurrency
for some minutes, reported minute by minute (``tadp bench-serve --soak MINUTES``).

The claim is the plateau: the resident memory's slope after the first minute (MB per minute, a least-squares
line through the per-minute samples), the drift of the p99 latency (the last third of the minutes against the
first third after the warm-up), open file descriptors, and every answer counted by status and every refusal by
cause (the service's own ``tadp_errors_total``)."""

from __future__ import annotations

import gzip
import json
import os
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from .service_load import request_for, resident_mb, running_service

__all__ = ["soak", "soak_markdown"]

# What each normal client sends, in turn: mostly real frames, some through the Open Inference Protocol, and bad
# bodies of three kinds (415 a wrong media type, 422 a cut point, 413 a gzip body inflating past the limit).
MIX = ("frame", "frame", "frame", "frame", "frame", "v2", "v2", "wrong_type", "not_whole_points", "too_large")


def _open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _errors_by_cause(base: str) -> dict[str, float]:
    import httpx

    out = {}
    for line in httpx.get(base + "/metrics", timeout=10).text.splitlines():
        if line.startswith("tadp_errors_total{"):
            out[line.split('"')[1]] = float(line.split()[-1])
    return out


class _Minute:
    def __init__(self):
        self.statuses: Counter = Counter()
        self.latencies: list[float] = []
        self.lock = threading.Lock()

    def add(self, status: str, seconds: float | None = None):
        with self.lock:
            self.statuses[status] += 1
            if seconds is not None:
                self.latencies.append(seconds * 1e3)


def _trickle(port: int, size: int, stop: threading.Event) -> str:
    """A client that announces ``size`` bytes and sends one a second: what the server answered."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(f"POST /detect HTTP/1.1\r\nHost: soak\r\nContent-Type: application/octet-stream\r\n"
                  f"Content-Length: {size}\r\n\r\n".encode() + b"\0" * 16)
        s.settimeout(1.0)
        while not stop.is_set():
            try:
                s.sendall(b"\0")
                data = s.recv(64)
            except socket.timeout:
                continue
            except OSError:
                return "slow: reset"
            return f"slow: HTTP {data[9:12].decode(errors='replace')}" if data else "slow: closed"
    return "slow: stopped"


def soak(onnx_path: str, clouds: list[np.ndarray], minutes: float, clients: int = 4, slow_clients: int = 4,
         threads: int = 2, seed: int = 0) -> dict:
    """Run the soak; returns per-minute rows and the summary (see the module docstring)."""
    import httpx

    rng = np.random.default_rng(seed)
    stamp = _stamp()  # before the run: the code the server runs is the code at its start
    with running_service(onnx_path, threads, max_concurrency=8) as (base, process):
        port = int(base.rsplit(":", 1)[1])
        model = httpx.get(base + "/v1/model", timeout=30).json()["metadata"]["tadp.preset"]
        stop = threading.Event()
        current = [_Minute()]
        bomb = gzip.compress(b"\0" * (65 << 20))  # 64 KiB that inflate past the default 64 MiB limit

        # Each client's order of kinds, drawn here: a Generator is not to be shared between threads.
        orders = [rng.permutation(len(MIX) * 10) % len(MIX) for _ in range(clients)]

        def normal(index: int):
            order = orders[index]
            with httpx.Client(base_url=base, timeout=120) as c:
                step = index
                while not stop.is_set():
                    kind = MIX[order[step % len(order)]]
                    cloud = clouds[step % len(clouds)]
                    step += 1
                    if kind in ("frame", "v2"):
                        path, body, headers = request_for("detect" if kind == "frame" else "v2", cloud, model)
                    elif kind == "wrong_type":
                        path, body, headers = "/detect", b"{}", {"Content-Type": "text/plain"}
                    elif kind == "not_whole_points":
                        path, body, headers = "/detect", cloud.tobytes()[:1001], {
                            "Content-Type": "application/octet-stream"}
                    else:
                        path, body, headers = "/detect", bomb, {"Content-Type": "application/octet-stream",
                                                                "Content-Encoding": "gzip"}
                    start = time.perf_counter()
                    try:
                        r = c.post(path, content=body, headers=headers)
                    except httpx.HTTPError as error:
                        current[0].add(f"{kind}: {type(error).__name__}")
                        continue
                    good = kind in ("frame", "v2") and r.status_code == 200
                    current[0].add(f"{kind}: HTTP {r.status_code}", time.perf_counter() - start if good else None)

        def slow():
            while not stop.is_set():
                outcome = _trickle(port, clouds[0].nbytes, stop)
                current[0].add(outcome)  # to the minute it ended in (a trickle spans minute boundaries)

        workers = [threading.Thread(target=normal, args=(i,), daemon=True) for i in range(clients)]
        workers += [threading.Thread(target=slow, daemon=True) for _ in range(slow_clients)]
        for w in workers:
            w.start()
        rows = []
        started = time.monotonic()
        for minute in range(int(np.ceil(minutes))):
            time.sleep(max(0.0, started + 60 * (minute + 1) - time.monotonic()))
            done, current[0] = current[0], _Minute()
            latencies = np.array(done.latencies) if done.latencies else np.array([np.nan])
            rows.append({"minute": minute + 1, "statuses": dict(sorted(done.statuses.items())),
                         "good": len(done.latencies),
                         "p50_ms": float(np.percentile(latencies, 50)), "p99_ms": float(np.percentile(latencies, 99)),
                         "rss_mb": resident_mb(process.pid), "open_fds": _open_fds(process.pid),
                         "errors_by_cause": _errors_by_cause(base)})
        stop.set()
        for w in workers:
            w.join(30)
        peak = resident_mb(process.pid, "VmHWM")
    return {"minutes": rows, "summary": _summary(rows, peak), "clients": clients, "slow_clients": slow_clients,
            "threads": threads, "stamp": stamp}


def _summary(rows: list[dict], peak_mb: float) -> dict:
    after = rows[1:] if len(rows) > 2 else rows  # the first minute is the warm-up
    x = np.array([r["minute"] for r in after], float)
    rss = np.array([r["rss_mb"] for r in after])
    slope = float(np.polyfit(x, rss, 1)[0]) if len(after) >= 2 else float("nan")
    third = max(1, len(after) // 3)
    first = float(np.median([r["p99_ms"] for r in after[:third]]))
    last = float(np.median([r["p99_ms"] for r in after[-third:]]))
    return {"rss_slope_mb_per_min": slope, "rss_first_mb": float(rss[0]), "rss_last_mb": float(rss[-1]),
            "peak_rss_mb": peak_mb, "p99_first_third_ms": first, "p99_last_third_ms": last,
            "p99_drift": last / first - 1, "open_fds_min": min(r["open_fds"] for r in after),
            "open_fds_max": max(r["open_fds"] for r in after),
            "answered": dict(sum((Counter(r["statuses"]) for r in rows), Counter())),
            "errors_by_cause": rows[-1]["errors_by_cause"]}


def _stamp() -> str:
    """The commit and the machine a soak ran on."""
    import subprocess

    from .run import machine_description

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "unknown"
    except OSError:
        commit = "unknown"
    machine = machine_description()
    return (f"commit {commit}; {machine['cpu']}, {machine['cores']} cores, "
            f"{' '.join(machine['isa']) or 'no AVX2'}")


def soak_markdown(result: dict) -> str:
    """The per-minute table and the summary, as the note and docs quote them."""
    lines = [f"Soak: {result['clients']} clients (real frames, V2, bad bodies) and {result['slow_clients']} slow "
             f"clients, {result['threads']} inference threads, {len(result['minutes'])} minutes "
             f"({result.get('stamp', '')}).", "",
             "| minute | good answers | p50 ms | p99 ms | RSS MB | open fds | answers by status |",
             "|---|---|---|---|---|---|---|"]
    for r in result["minutes"]:
        statuses = ", ".join(f"{k} {v}" for k, v in r["statuses"].items())
        lines.append(f"| {r['minute']} | {r['good']} | {r['p50_ms']:.0f} | {r['p99_ms']:.0f} | {r['rss_mb']:.0f} | "
                     f"{r['open_fds']} | {statuses} |")
    s = result["summary"]
    lines += ["", f"RSS slope after the first minute: {s['rss_slope_mb_per_min']:+.2f} MB/min "
                  f"({s['rss_first_mb']:.0f} -> {s['rss_last_mb']:.0f} MB; peak {s['peak_rss_mb']:.0f}); "
                  f"p99 drift {100 * s['p99_drift']:+.1f} % ({s['p99_first_third_ms']:.0f} -> "
                  f"{s['p99_last_third_ms']:.0f} ms); open fds {s['open_fds_min']}-{s['open_fds_max']}.",
              "", "Errors by cause (the service's counters): " + ", ".join(
                  f"{k} {v:.0f}" for k, v in sorted(s["errors_by_cause"].items()) if v)]
    return "\n".join(lines) + "\n"


def write(result: dict, json_path: str | None, markdown_path: str | None) -> str:
    text = soak_markdown(result)
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2))
    if markdown_path:
        Path(markdown_path).write_text(text)
    return text
