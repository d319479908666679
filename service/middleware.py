"""Request metrics around every request, and the last answer to an unexpected failure.

Metric labels are the matched route's path template (a new route is labelled by its own path, unknown
paths as "other"). An unexpected failure in any route is answered here as the JSON 500 ``internal``. The
concurrency limit is not here: a route takes an inference slot once its body is read
(:meth:`tadp.service.deps.AppState.inference_slot`), so health, readiness, metrics and metadata never wait on
one."""

from __future__ import annotations

import time

from fastapi import FastAPI, Request

from .deps import AppState
from .errors import internal_error

__all__ = ["install_guard"]


def route_label(app: FastAPI, request: Request) -> str:
    """The path template of the route that handled ``request`` (the router records it in the scope), or
    "other". Asked after the call: FastAPI's nested routers do not say beforehand which route will match. A
    request refused before routing (busy) is labelled by its path where that is a documented one."""
    route = getattr(request.scope.get("route"), "path", None)
    if route:
        return route
    return request.url.path if request.url.path in app.openapi()["paths"] else "other"


def install_guard(app: FastAPI, state: AppState) -> None:
    metrics = state.metrics

    async def answer(request: Request, call_next):
        try:
            return await call_next(request)
        except Exception as exc:  # answered here, so the connection stays usable (see internal_error)
            return internal_error(request, exc, metrics)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        start = time.perf_counter()
        response = await answer(request, call_next)
        label = route_label(app, request)
        metrics.requests.labels(label, str(response.status_code)).inc()
        metrics.latency.labels(label).observe(time.perf_counter() - start)
        return response
