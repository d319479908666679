"""Property-based fuzzing of the service's body layer (hypothesis): multipart forms and gzip bodies, mutated,
read in random chunks, with a fixed example budget per case.

Property: :func:`tadp.service.body.read_cloud_request` returns a cloud within the limits or raises
:class:`~tadp.service.errors.ApiError` with a 4xx status (what the client gets); never another exception, never
more than 10 s (a hang), never a peak allocation beyond what the limits admit (the decoders' own bound,
``allocation_limit``). Derandomized; the counts appear in pytest's summary beside the decoders'."""

from __future__ import annotations

import asyncio
import gzip
import time
import tracemalloc
from collections import Counter

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tadp.core.cloud_formats import DecodeLimits
from tadp.service.body import read_cloud_request
from tadp.service.errors import ApiError
from tadp.service.metrics import Metrics
from tadp.service.settings import Settings
from tadp.service.uploads import UploadPolicy
from cloud_samples import CLOUD, valid_files
from support import FUZZ_REPORT
from fuzzing import BUDGET, FUZZ, SECONDS, allocation_limit, mutated

LIMITS = DecodeLimits(point_dim=4, max_points=10_000, max_bytes=1 << 20)
POLICY = UploadPolicy.from_settings(Settings(max_body_bytes=LIMITS.max_bytes), Metrics())  # the service's defaults
BOUNDARY = "b0undary"
FILES = valid_files()
NAMES = {"bin": "cloud.bin", "npy": "cloud.npy", "pcd": "cloud.pcd", "ply": "cloud.ply"}
CALIB = (b"P2: 7.2e2 0 6.1e2 4.5e1 0 7.2e2 1.7e2 -3.4e-1 0 0 1 2.7e-3\nR0_rect: 1 0 0 0 1 0 0 0 1\n"
         b"Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")


def form(kind: str, payload: bytes, calib: bool) -> bytes:
    parts = [b"--" + BOUNDARY.encode() + b"\r\nContent-Disposition: form-data; name=\"file\"; filename=\""
             + NAMES[kind].encode() + b"\"\r\nContent-Type: application/octet-stream\r\n\r\n" + payload + b"\r\n"]
    if calib:
        parts.append(b"--" + BOUNDARY.encode() + b"\r\nContent-Disposition: form-data; name=\"calib\"\r\n\r\n"
                     + CALIB + b"\r\n")
    return b"".join(parts) + b"--" + BOUNDARY.encode() + b"--\r\n"


FORMS = [form(kind, data, calib) for kind, files in FILES.items() for data in files for calib in (False, True)]
GZIPPED = {kind: [gzip.compress(data) for data in files] for kind, files in FILES.items()}
MEDIA = {"bin": "application/octet-stream", "npy": "application/x-npy", "pcd": "application/x-pcd",
         "ply": "application/x-ply"}


def outcome(body: bytes, headers: dict[str, str], cuts: list[int]) -> str:
    """Read ``body`` as a request (delivered in chunks cut at ``cuts``) and classify the result."""
    edges = sorted({min(c, len(body)) for c in cuts} | {0, len(body)})
    chunks = [body[a:b] for a, b in zip(edges, edges[1:])] or [b""]
    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]

    async def receive():
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    from starlette.requests import Request

    scope = {"type": "http", "method": "POST", "path": "/detect", "query_string": b"",
             "headers": [(k.lower().encode(), v.encode("latin1")) for k, v in headers.items()]}
    start = time.perf_counter()
    tracemalloc.start()
    try:
        cloud = asyncio.run(read_cloud_request(Request(scope, receive), LIMITS, POLICY))
    except ApiError as error:
        assert 400 <= error.status < 500, (error.status, error.code, error.message)
        result = f"HTTP {error.status}"
    else:
        assert cloud.points.dtype == np.float32 and cloud.points.shape[1] == 4
        assert len(cloud.points) <= LIMITS.max_points
        result = "decoded" + (" with calib" if cloud.calib is not None else "")
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak <= allocation_limit(LIMITS), f"{len(body)} bytes allocated {peak} bytes"
    assert time.perf_counter() - start < SECONDS
    return result


def run(name: str, strategy) -> None:
    counts = Counter()

    @FUZZ
    @given(strategy, st.lists(st.integers(0, 4096), max_size=6))
    def one(case, cuts):
        body, headers = case
        counts[outcome(body, headers, cuts)] += 1

    one()
    FUZZ_REPORT[name] = counts
    assert sum(counts.values()) >= min(BUDGET, 50), counts  # the budget really ran


boundaries = st.sampled_from([BOUNDARY, BOUNDARY, "other", "", '"' + BOUNDARY + '"', BOUNDARY + "; x=1"])


@st.composite
def mutated_forms(draw):
    content_type = f"multipart/form-data; boundary={draw(boundaries)}"
    return draw(mutated(FORMS)), {"content-type": content_type}


@st.composite
def mutated_gzip(draw):
    kind = draw(st.sampled_from(list(GZIPPED)))
    return draw(mutated(GZIPPED[kind])), {"content-type": MEDIA[kind], "content-encoding": "gzip"}


def test_mutated_multipart_forms():
    run("multipart mutated", mutated_forms())


def test_mutated_gzip_bodies():
    run("gzip mutated", mutated_gzip())


def test_the_valid_forms_and_gzip_bodies_decode():
    """The seeds themselves: every valid form and gzip body gives the cloud (so the mutations start from sense)."""
    for body in FORMS:
        assert outcome(body, {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}, [17, 300]) \
            .startswith("decoded")
    for kind, bodies in GZIPPED.items():
        for body in bodies:
            assert outcome(body, {"content-type": MEDIA[kind], "content-encoding": "gzip"}, [5]) == "decoded"
    assert len(CLOUD) == 3
