"""Concurrency limit and request metrics, around every request.

Metric labels are the matched route's path template (a new route is labelled by its own path, unknown
paths as "other"); health, readiness, metrics and the docs are exempt from the concurrency limit. An
unexpected failure in any route is answered here as the JSON 500 ``internal``."""

from __future__ import annotations

import time

from fastapi import FastAPI, Request

from .deps import AppState
from .errors import error_response_for, internal_error, is_open_inference

__all__ = ["install_guard", "EXEMPT", "is_exempt"]

EXEMPT = {"/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/redoc", "/docs/oauth2-redirect"}


def is_exempt(path: str) -> bool:
    """Health, readiness, metrics, the docs, and every Open Inference Protocol route but inference."""
    return path in EXEMPT or (is_open_inference(path) and not path.endswith("/infer"))


def route_label(app: FastAPI, request: Request) -> str:
    """The path template of the route that handled ``request`` (the router records it in the scope), or
    "other". Asked after the call: FastAPI's nested routers do not say beforehand which route will match. A
    request refused before routing (busy) is labelled by its path where that is a documented one."""
    route = getattr(request.scope.get("route"), "path", None)
    if route:
        return route
    return request.url.path if request.url.path in app.openapi()["paths"] else "other"


def install_guard(app: FastAPI, state: AppState) -> None:
    metrics, settings = state.metrics, state.settings

    async def answer(request: Request, call_next):
        try:
            return await call_next(request)
        except Exception as exc:  # answered here, so the connection stays usable (see internal_error)
            return internal_error(request, exc, metrics)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        start = time.perf_counter()
        if is_exempt(request.url.path):
            response = await answer(request, call_next)
        elif state.in_flight >= settings.max_concurrency:
            metrics.errors.labels("busy").inc()
            response = error_response_for(request, 503, "busy",
                                          f"{settings.max_concurrency} requests in progress; retry shortly",
                                          {"Retry-After": "1"})
        else:
            state.in_flight += 1
            metrics.in_flight.inc()
            try:
                response = await answer(request, call_next)
            finally:
                state.in_flight -= 1
                metrics.in_flight.dec()
        label = route_label(app, request)
        metrics.requests.labels(label, str(response.status_code)).inc()
        metrics.latency.labels(label).observe(time.perf_counter() - start)
        return response
