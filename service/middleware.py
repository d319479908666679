"""Concurrency limit and request metrics, around every request.

Metric labels are the matched route's path template (a new route is labelled by its own path, unknown
paths as "other"); health, readiness, metrics and the docs are exempt from the concurrency limit."""

from __future__ import annotations

import time

from fastapi import FastAPI, Request
from starlette.routing import Match

from .deps import AppState
from .errors import error_response

__all__ = ["install_guard", "EXEMPT"]

EXEMPT = {"/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/redoc", "/docs/oauth2-redirect"}


def route_label(app: FastAPI, request: Request) -> str:
    for route in app.router.routes:
        match, _ = route.matches(request.scope)
        if match == Match.FULL:
            return getattr(route, "path", "other")
    return "other"


def install_guard(app: FastAPI, state: AppState) -> None:
    metrics, settings = state.metrics, state.settings

    @app.middleware("http")
    async def guard(request: Request, call_next):
        start = time.perf_counter()
        label = route_label(app, request)
        if label in EXEMPT:
            response = await call_next(request)
        elif state.in_flight >= settings.max_concurrency:
            metrics.errors.labels("busy").inc()
            response = error_response(503, "busy", f"{settings.max_concurrency} requests in progress; retry shortly",
                                      {"Retry-After": "1"})
        else:
            state.in_flight += 1
            metrics.in_flight.inc()
            try:
                response = await call_next(request)
            finally:
                state.in_flight -= 1
                metrics.in_flight.dec()
        metrics.requests.labels(label, str(response.status_code)).inc()
        metrics.latency.labels(label).observe(time.perf_counter() - start)
        return response
