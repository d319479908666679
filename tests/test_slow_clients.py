"""Slow and idle clients against a real ``tadp serve`` process: trickling uploads get 408 within their deadline
while normal clients are served, idle and slow-header connections are closed, uploads have their own budget, and
SIGTERM cuts trickling uploads while the inference in flight finishes."""

from __future__ import annotations

import asyncio
import signal
import socket
import statistics
import threading
import time

import httpx
import numpy as np
import pytest

from tadp.service.errors import ApiError
from tadp.service.metrics import Metrics
from tadp.service.settings import Settings
from tadp.service.uploads import UploadPolicy
from support import load_frame, running_server

BODY_TIMEOUT_S = 3.0
HEADER_TIMEOUT_S = 3.0
SETTINGS = dict(body_timeout_s=BODY_TIMEOUT_S, body_idle_timeout_s=2.0, header_timeout_s=HEADER_TIMEOUT_S,
                max_concurrency=2, max_uploads=100)
OCTET = {"Content-Type": "application/octet-stream"}


@pytest.fixture(scope="module")
def frame(kitti_dir):
    return load_frame(kitti_dir, "000008")


@pytest.fixture(scope="module")
def server(shipped_onnx):
    with running_server(shipped_onnx[0], **SETTINGS) as (base, process):
        yield base, process


def port_of(base: str) -> int:
    return int(base.rsplit(":", 1)[1])


class Trickler(threading.Thread):
    """A client that announces a whole cloud, sends 16 bytes, then one byte every half second until the server
    answers or closes: what it got back (status line) and when, relative to its start."""

    def __init__(self, port: int, size: int, run_s: float = 20.0):
        super().__init__(daemon=True)
        self.port, self.size, self.run_s = port, size, run_s
        self.status: int | None = None
        self.closed_after: float | None = None
        self.connected = threading.Event()

    def run(self):
        with socket.create_connection(("127.0.0.1", self.port), timeout=5) as s:
            s.sendall(f"POST /detect HTTP/1.1\r\nHost: t\r\nContent-Type: application/octet-stream\r\n"
                      f"Content-Length: {self.size}\r\n\r\n".encode() + b"\0" * 16)
            self.connected.set()
            start, data = time.monotonic(), b""
            s.settimeout(0.5)
            while time.monotonic() - start < self.run_s:
                try:
                    s.sendall(b"\0")
                    chunk = s.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not chunk:
                    break
                data += chunk
            self.closed_after = time.monotonic() - start
            if data.startswith(b"HTTP/1.1 "):
                self.status = int(data[9:12])


def post(base: str, frame: np.ndarray) -> tuple[int, float]:
    start = time.perf_counter()
    r = httpx.post(base + "/detect", content=frame.tobytes(), headers=OCTET, timeout=120)
    return r.status_code, time.perf_counter() - start


def errors(base: str, cause: str) -> float:
    for line in httpx.get(base + "/metrics", timeout=10).text.splitlines():
        if line.startswith(f'tadp_errors_total{{cause="{cause}"}}'):
            return float(line.split()[-1])
    return 0.0


@pytest.mark.parametrize("count", [8, 64])
def test_trickling_uploads_get_408_in_time_and_normal_clients_are_served(server, frame, count):
    base, _ = server
    unloaded = statistics.median(post(base, frame)[1] for _ in range(3))
    before = errors(base, "upload_timeout")
    tricklers = [Trickler(port_of(base), frame.nbytes) for _ in range(count)]
    for t in tricklers:
        t.start()
    for t in tricklers:
        assert t.connected.wait(10)
    loaded = []
    while any(t.is_alive() for t in tricklers) and len(loaded) < 12:
        status, seconds = post(base, frame)
        assert status == 200  # an inference slot is taken after the body: tricklers hold none (max_concurrency 2)
        loaded.append(seconds)
    for t in tricklers:
        t.join(30)
    assert len(loaded) >= 3
    # The baseline measured before and after the tricklers, the slower counting: a busy spell of the other test
    # worker slows the loaded requests and one baseline alike, not the tricklers' doing.
    unloaded = max(unloaded, statistics.median(post(base, frame)[1] for _ in range(3)))
    assert statistics.median(loaded) <= 2.5 * unloaded, (loaded, unloaded)
    assert all(t.status == 408 for t in tricklers), [t.status for t in tricklers]
    # The deadline: 3 s plus 1 s per 64 KiB received (a few bytes here); closed within it plus 2 s.
    assert all(BODY_TIMEOUT_S - 0.5 <= t.closed_after <= BODY_TIMEOUT_S + 2 for t in tricklers), \
        [t.closed_after for t in tricklers]
    assert errors(base, "upload_timeout") - before == count


def test_idle_connections_do_not_stop_the_service_and_are_closed(server, frame):
    base, _ = server
    before = errors(base, "header_timeout")
    idle = [socket.create_connection(("127.0.0.1", port_of(base)), timeout=5) for _ in range(300)]
    try:
        opened = time.monotonic()
        assert post(base, frame)[0] == 200 and httpx.get(base + "/healthz").status_code == 200
        closed = []
        for s in idle:
            s.settimeout(max(0.1, opened + HEADER_TIMEOUT_S + 2 - time.monotonic()))
            try:
                closed.append(s.recv(16) == b"")  # closed without an answer: it sent nothing
            except (socket.timeout, ConnectionError):
                closed.append(False)
        assert all(closed) and time.monotonic() - opened <= HEADER_TIMEOUT_S + 2.5
        assert errors(base, "header_timeout") - before >= 300
    finally:
        for s in idle:
            s.close()


def test_headers_sent_byte_by_byte_get_408_and_are_closed(server):
    base, _ = server
    request = b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-Padding: " + b"a" * 200 + b"\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port_of(base)), timeout=5) as s:
        start, answer = time.monotonic(), b""
        s.settimeout(0.3)
        for byte in request:
            try:
                s.sendall(bytes([byte]))
                answer += s.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                break
            if answer:
                break
        assert answer.startswith(b"HTTP/1.1 408"), answer[:80]
        assert time.monotonic() - start <= HEADER_TIMEOUT_S + 2
    assert httpx.get(base + "/healthz").status_code == 200


def test_keep_alive_connections_get_a_new_header_deadline_after_each_response(server):
    base, _ = server
    with socket.create_connection(("127.0.0.1", port_of(base)), timeout=10) as s:
        for _ in range(3):  # three requests on one connection, each well within its own deadline
            time.sleep(HEADER_TIMEOUT_S / 3)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
            answer = b""
            while b'{"status":"ok"}' not in answer:
                chunk = s.recv(4096)
                assert chunk, "closed before the answer"
                answer += chunk
            assert answer.startswith(b"HTTP/1.1 200")


def _held_reads(policy: UploadPolicy, sizes: list[int | None]):
    """Start a read for each body size (None: no Content-Length) whose client then sends nothing; return what
    each read raised (None while it still waits) once all have started."""
    from starlette.requests import Request

    from tadp.service.body import read_body

    async def main():
        never = asyncio.Event()

        async def receive():
            await never.wait()

        results = []

        async def one(size):
            headers = [] if size is None else [(b"content-length", str(size).encode())]
            scope = {"type": "http", "method": "POST", "path": "/detect", "query_string": b"", "headers": headers}
            try:
                await read_body(Request(scope, receive), 1 << 20, policy)
            except ApiError as error:
                results.append((size, error.status, error.code))

        tasks = [asyncio.create_task(one(size)) for size in sizes]
        await asyncio.sleep(0.05)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return results, policy.budget.uploads, policy.budget.reserved

    return asyncio.run(main())


def test_uploads_have_their_own_slots_and_memory_budget():
    """Bodies being read: at most max_uploads, holding at most upload_memory_bytes (each its Content-Length, or
    the body limit when it has none); past either, 503 uploads_busy; a read that ends returns its share."""
    settings = Settings(max_body_bytes=1 << 20, max_uploads=2, upload_memory_bytes=1 << 21)
    refused, uploads, reserved = _held_reads(UploadPolicy.from_settings(settings, Metrics()), [1000, 2000, 10])
    assert refused == [(10, 503, "uploads_busy")] and (uploads, reserved) == (0, 0)
    refused, *_ = _held_reads(UploadPolicy.from_settings(settings.model_copy(update={"max_uploads": 10}), Metrics()),
                              [None, 1 << 20, 1])  # no length reserves the limit: 2 MiB are spent
    assert refused == [(1, 503, "uploads_busy")]
    with pytest.raises(ValueError, match="upload_memory_bytes"):
        Settings(max_body_bytes=1 << 21, upload_memory_bytes=1 << 20)


def test_sigterm_cuts_trickling_uploads_and_lets_the_inference_finish(shipped_onnx, frame):
    with running_server(shipped_onnx[0], graceful_shutdown_s="20", **SETTINGS) as (base, process):
        tricklers = [Trickler(port_of(base), frame.nbytes) for _ in range(8)]
        for t in tricklers:
            t.start()
        for t in tricklers:
            assert t.connected.wait(10)
        idle = [socket.create_connection(("127.0.0.1", port_of(base)), timeout=5) for _ in range(50)]
        result = {}

        def in_flight():
            result["status"] = post(base, np.tile(frame, (3, 1)))[0]

        normal = threading.Thread(target=in_flight)
        normal.start()
        deadline = time.monotonic() + 10
        while "tadp_in_flight 1.0" not in httpx.get(base + "/metrics").text:
            assert time.monotonic() < deadline, "the inference never started"
            time.sleep(0.02)
        signalled = time.monotonic()
        process.send_signal(signal.SIGTERM)
        for t in tricklers:
            t.join(10)
        normal.join(60)
        process.wait(timeout=25)
        exited = time.monotonic() - signalled
        for s in idle:
            s.close()
    assert result["status"] == 200  # the inference in flight finished and was answered
    assert all(t.status == 503 for t in tricklers), [t.status for t in tricklers]
    assert all(t.closed_after < BODY_TIMEOUT_S for t in tricklers)  # cut at SIGTERM, not at their deadline
    # uvicorn re-raises the signal once it has shut down, so the exit status is the SIGTERM's own
    assert exited < 20 and process.returncode in (0, -signal.SIGTERM)
