"""Prometheus metrics of one app instance (its own registry, so tests can build several apps)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["Metrics"]


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.requests = Counter("tadp_requests_total", "HTTP requests", ["path", "status"], registry=self.registry)
        self.latency = Histogram("tadp_request_seconds", "request latency", ["path"], registry=self.registry,
                                 buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))
        self.points = Histogram("tadp_points_per_request", "points per detect request", registry=self.registry,
                                buckets=(0, 1e3, 1e4, 3e4, 6e4, 1.2e5, 2.5e5, 5e5, 1e6, 2e6))
        self.errors = Counter("tadp_errors_total", "rejected requests by cause", ["cause"], registry=self.registry)
        self.in_flight = Gauge("tadp_in_flight", "inferences running", registry=self.registry)
        self.uploads = Gauge("tadp_uploads", "request bodies being read", registry=self.registry)
        self.upload_reserved = Gauge("tadp_upload_reserved_bytes", "bytes reserved by the bodies being read",
                                     registry=self.registry)
