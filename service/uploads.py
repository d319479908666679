"""Bodies being read: how many at once and how much memory they may hold (:class:`UploadBudget`), and how long a
client may take to send one (:class:`BodyDeadline`).

A body's deadline starts at ``body_timeout_s`` and grows by one second for every ``body_min_rate_bytes_s`` bytes
received (Apache's mod_reqtimeout ``MinRate``): a client that keeps up the minimum average rate is never cut
off, one that trickles is, whatever size it announced. No byte for ``body_idle_timeout_s`` ends it too. Both end
in 408 with the connection closed, counted as ``errors{cause="upload_timeout"}``.

The budget reserves each body's ``Content-Length`` while it is read (``max_body_bytes`` where the length is
unknown, or the body is gzip and may inflate up to it), so ``max_uploads`` bodies of the largest size never hold
more than ``upload_memory_bytes``; past either bound a new upload gets 503 with ``Retry-After``
(``errors{cause="uploads_busy"}``). Inference slots (``max_concurrency``) are taken only after the body is read:
a slow upload holds an upload slot, never an inference slot."""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

from .errors import ApiError
from .metrics import Metrics

__all__ = ["UploadBudget", "BodyDeadline", "UploadPolicy", "upload_timeout"]


class UploadBudget:
    """Upload slots and reserved bytes of one app. Used from the event loop only (no lock needed)."""

    def __init__(self, max_uploads: int, memory_bytes: int, metrics: Metrics):
        self.max_uploads, self.memory_bytes, self.metrics = max_uploads, memory_bytes, metrics
        self.uploads = 0
        self.reserved = 0

    @contextmanager
    def reserve(self, nbytes: int):
        """Hold one upload slot and ``nbytes`` of the budget while the body is read; 503 when either is spent."""
        if self.uploads >= self.max_uploads:
            raise ApiError(503, "uploads_busy", f"{self.max_uploads} uploads in progress; retry shortly",
                           {"Retry-After": "1"})
        if self.reserved + nbytes > self.memory_bytes:
            raise ApiError(503, "uploads_busy", f"the uploads in progress hold {self.reserved} of "
                           f"{self.memory_bytes} bytes; {nbytes} more do not fit; retry shortly", {"Retry-After": "1"})
        self.uploads += 1
        self.reserved += nbytes
        self.metrics.uploads.set(self.uploads)
        self.metrics.upload_reserved.set(self.reserved)
        try:
            yield
        finally:
            self.uploads -= 1
            self.reserved -= nbytes
            self.metrics.uploads.set(self.uploads)
            self.metrics.upload_reserved.set(self.reserved)


@dataclass
class BodyDeadline:
    """When the next chunk of a body must have arrived, on the monotonic clock."""

    timeout_s: float
    min_rate_bytes_s: int
    idle_timeout_s: float

    def __post_init__(self):
        self.started = time.monotonic()
        self.received = 0

    def received_chunk(self, nbytes: int) -> None:
        self.received += nbytes

    def wait_s(self) -> float:
        """How long the next chunk may take: the idle bound, or what is left of the rate deadline if less
        (0 or below: the deadline has passed)."""
        deadline = self.started + self.timeout_s + self.received / self.min_rate_bytes_s
        return min(self.idle_timeout_s, deadline - time.monotonic())


def upload_timeout(deadline: BodyDeadline, declared: int | None) -> ApiError:
    """The 408 of a body that missed its deadline; the connection is closed after it."""
    elapsed = time.monotonic() - deadline.started
    of = f" of {declared}" if declared is not None else ""
    return ApiError(408, "upload_timeout",
                    f"the body did not arrive in time: {deadline.received}{of} bytes in {elapsed:.1f} s (the deadline "
                    f"is {deadline.timeout_s:g} s plus 1 s per {deadline.min_rate_bytes_s} bytes received, and at most "
                    f"{deadline.idle_timeout_s:g} s without a byte)", {"Connection": "close"})


@dataclass
class UploadPolicy:
    """An app's budget and deadline settings, which :func:`tadp.service.body.read_body` applies."""

    budget: UploadBudget
    timeout_s: float
    min_rate_bytes_s: int
    idle_timeout_s: float

    @classmethod
    def from_settings(cls, settings, metrics: Metrics) -> "UploadPolicy":
        return cls(UploadBudget(settings.max_uploads, settings.upload_memory_bytes, metrics), settings.body_timeout_s,
                   settings.body_min_rate_bytes_s, settings.body_idle_timeout_s)

    def deadline(self) -> BodyDeadline:
        return BodyDeadline(self.timeout_s, self.min_rate_bytes_s, self.idle_timeout_s)
