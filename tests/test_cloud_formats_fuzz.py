"""Property-based fuzzing of the cloud decoders (hypothesis), with a fixed example budget per format.

Property: for any bytes, a decoder returns a valid cloud (``[N, 4]`` float32, at most the point limit) or
raises CloudFormatError; never another exception, never more than 10 s (a hang), never a peak allocation beyond a few
copies of what the limits admit (tracemalloc, numpy's buffers included), whatever a header declares. Inputs are
valid files of every variant mutated (byte flips, truncation, insertion, deletion, header tokens swapped for
nasty ones) and headers built from random field values. ``TADP_FUZZ_EXAMPLES`` sets the budget (default 400 per
test); the run is derandomized, so CI explores the same inputs each time, and the counts appear in pytest's
summary."""

from __future__ import annotations

import time
import tracemalloc
from collections import Counter

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tadp.core.cloud_formats import CloudFormatError, DecodeLimits, decode_cloud
from cloud_samples import valid_files
from support import FUZZ_REPORT
from fuzzing import BUDGET, FUZZ, NASTY, SECONDS, allocation_limit, mutated

LIMITS = DecodeLimits(point_dim=4, max_points=10_000, max_bytes=1 << 20)
PEAKS: dict[str, int] = {}  # the largest allocation peak seen per format, for the summary
SEEDS = valid_files(np.random.default_rng(0).normal(0, 10, (20, 4)).astype(np.float32))


def outcome(kind: str, data: bytes, limits: DecodeLimits = LIMITS) -> str:
    start = time.perf_counter()
    tracemalloc.start()
    try:
        cloud = decode_cloud(data, kind, limits)
    except CloudFormatError:
        result = "refused"
    else:
        assert isinstance(cloud, np.ndarray) and cloud.dtype == np.float32 and cloud.ndim == 2, cloud
        assert cloud.shape[1] == 4 and len(cloud) <= limits.max_points
        result = "decoded"
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    PEAKS[kind] = max(PEAKS.get(kind, 0), peak)
    assert peak <= allocation_limit(limits), f"{kind} decode of {len(data)} bytes allocated {peak} bytes"
    assert time.perf_counter() - start < SECONDS, f"{kind} decode of {len(data)} bytes took over {SECONDS} s"
    return result


words = st.sampled_from([b.decode("latin1") for b in NASTY] + ["x", "y", "z", "intensity", "rgb", "4", "1"])


def _maybe(draw, valid: str) -> str:
    """The valid value most of the time, else a random run of words (so examples reach deep checks too)."""
    return valid if draw(st.integers(0, 2)) else " ".join(draw(st.lists(words, max_size=5)))


@st.composite
def random_pcd(draw) -> bytes:
    n = draw(st.integers(0, 12))
    valid = {"FIELDS": "x y z intensity", "SIZE": "4 4 4 4", "TYPE": "F F F F", "COUNT": "1 1 1 1",
             "WIDTH": str(n), "HEIGHT": "1", "POINTS": str(n)}
    keys = [k for k in valid if draw(st.integers(0, 5))]  # now and then a key is missing
    data = draw(st.sampled_from(["ascii", "binary", "binary_compressed", "x", ""]))
    header = "VERSION 0.7\n" + "".join(f"{k} {_maybe(draw, valid[k])}\n" for k in keys) + f"DATA {data}\n"
    rows = st.lists(words, max_size=60).map(lambda w: " ".join(w).replace(" 4 ", "\n").encode("latin1"))
    body = draw(st.one_of(st.binary(max_size=256), rows))
    return header.encode("latin1") + body


@st.composite
def random_ply(draw) -> bytes:
    encoding = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "x"]))
    lines = ["ply", f"format {encoding} 1.0"]
    for _ in range(draw(st.integers(0, 3))):
        lines.append(f"element {draw(st.sampled_from(['vertex', 'vertex', 'face']))} {_maybe(draw, '3')}")
        for _ in range(draw(st.integers(0, 5))):
            kind = draw(st.sampled_from(["float", "float", "double", "uchar", "list", "int", "x"]))
            lines.append(f"property {kind} {draw(st.sampled_from(['x', 'y', 'z', 'intensity', 'X', 'i']))}")
    lines.append("end_header")
    body = draw(st.one_of(st.binary(max_size=256),
                          st.lists(words, max_size=40).map(lambda w: " ".join(w).encode("latin1"))))
    return ("\n".join(lines) + "\n").encode("latin1") + body


literal = st.recursive(
    st.one_of(st.integers(-5, 2 ** 41), st.floats(allow_nan=True), st.booleans(), st.none(), st.text(max_size=3),
              st.complex_numbers(max_magnitude=10)),
    lambda inner: st.tuples(inner, inner) | st.lists(inner, max_size=3).map(tuple) | st.lists(inner, max_size=3),
    max_leaves=6)


@st.composite
def random_npy(draw) -> bytes:
    header = {"descr": draw(st.sampled_from(["<f4", "<f8", ">f8", "|f4", "<i4", "|O", 1, None, [("x", "<f4")]])),
              "fortran_order": draw(st.sampled_from([True, False, "no", 0, None])),
              "shape": draw(st.one_of(literal, st.tuples(st.integers(-2, 20), st.integers(-2, 70)),
                                      st.tuples(st.integers(0, 20), st.just(4))))}
    if draw(st.booleans()):
        del header[draw(st.sampled_from(list(header)))]
    text = repr(header).encode("latin1", "replace")
    text += b" " * (-(11 + len(text)) % 64) + b"\n"
    version = draw(st.sampled_from([1, 1, 2, 9]))
    length = len(text).to_bytes(2 if version == 1 else 4, "little")
    return b"\x93NUMPY" + bytes([version, 0]) + length + text + draw(st.binary(max_size=512))


def run(name: str, kind: str, strategy, limits: DecodeLimits = LIMITS) -> None:
    counts = Counter()

    @FUZZ
    @given(strategy)
    def one(data):
        counts[outcome(kind, data, limits)] += 1

    one()
    FUZZ_REPORT[name] = counts
    assert sum(counts.values()) >= min(BUDGET, 50), counts  # the budget really ran


@pytest.mark.parametrize("kind", ["bin", "npy", "pcd", "ply"])
def test_mutated_valid_files(kind):
    run(f"{kind} mutated", kind, mutated(SEEDS[kind]))


@pytest.mark.parametrize("kind, strategy", [("pcd", random_pcd()), ("ply", random_ply()), ("npy", random_npy())],
                         ids=["pcd", "ply", "npy"])
def test_random_headers(kind, strategy):
    run(f"{kind} random header", kind, strategy)


def test_random_bytes_for_every_format():
    for kind in ("bin", "npy", "pcd", "ply"):
        run(f"{kind} random bytes", kind, st.binary(max_size=512))


def test_bin_with_any_point_dim():
    counts = Counter()

    @FUZZ
    @given(st.binary(max_size=512), st.integers(-3, 80))
    def one(data, point_dim):
        counts[outcome("bin", data, DecodeLimits(point_dim, 10_000, 1 << 20))] += 1

    one()
    FUZZ_REPORT["bin any point_dim"] = counts


def test_the_allocation_check_sees_the_decoded_cloud():
    """The tracer counts numpy's buffers: decoding 10,000 points shows their 160 kB, so a decoder that allocated
    what a header claims would be seen."""
    cloud = np.random.default_rng(1).normal(0, 10, (10_000, 4)).astype(np.float32)
    PEAKS.pop("bin", None)
    assert outcome("bin", cloud.tobytes()) == "decoded"
    assert cloud.nbytes <= PEAKS["bin"] <= allocation_limit(LIMITS)
