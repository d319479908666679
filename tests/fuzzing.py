"""What the fuzz tests share: the example budget and settings, the time and allocation bounds, the nasty header
tokens and the mutation strategy (byte flips, truncation, insertion, deletion, tokens swapped)."""

from __future__ import annotations

import os
import re

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from tadp.core.cloud_formats import DecodeLimits

BUDGET = int(os.environ.get("TADP_FUZZ_EXAMPLES", "400"))
FUZZ = settings(max_examples=BUDGET, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
# A bound that catches a hang (a decoder looping on a bad length), not a speed: under tracemalloc, on this shared
# host with a third of its time stolen, one mutated 1 MB form took 2.1 s to be refused.
SECONDS = 10.0
NASTY = [b"-1", b"0", b"1", b"4", b"65", b"4097", b"99999999999999999999", b"1e309", b"nan", b"inf", b"x", b"y",
         b"_", b"", b"'a'", b"None", b"True", b"(1,)", b"((3,), 4)", b"3j", b"{}", b"[", b"(", b"ascii", b"binary",
         b"binary_compressed", b"F", b"U", b"I", b"8", b"float", b"list", b"vertex", b"end_header", b"DATA",
         b"\xff\xfe", b"'<f4'", b"'|O'", b"False", b"(100000000000, 4)", b"(3, 4.0)"]


def allocation_limit(limits: DecodeLimits) -> int:
    """The most a decode may allocate at its peak (Python and numpy, as tracemalloc sees them): a few copies of
    the largest body the limits admit, or of the largest cloud at the widest point; never what a header claims."""
    return 4 * max(limits.max_bytes, limits.max_points * max(limits.point_dim, 4) * 8)


@st.composite
def mutated(draw, seeds: list[bytes]) -> bytes:
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "token", "token"]))
        pos = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[pos] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[pos:]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(max_size=16))
        elif op == "delete":
            del data[pos:pos + draw(st.integers(1, 16))]
        else:  # swap one token of the header (its first 400 bytes) for a nasty one
            tokens = list(re.finditer(rb"[^\s,:{}()]+", bytes(data[:400])))
            if tokens:
                token = draw(st.sampled_from(tokens))
                data[token.start():token.end()] = draw(st.sampled_from(NASTY))
    return bytes(data)
