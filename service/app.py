"""The HTTP API's app factory: ``POST /detect``, health, readiness, metrics and model endpoints, and the Open
Inference Protocol (KServe V2) under ``/v2``.

A thin app: the onnxruntime session is created once in the lifespan (or handed in, already checked, by
``tadp serve``), warmed up, shared by all requests and run in a worker thread. Routes live in
:mod:`tadp.service.routes`, their dependencies in :mod:`tadp.service.deps`, body handling in
:mod:`tadp.service.body`; every rejection is a JSON error ``{"error": {"code", "message"}}``
(:mod:`tadp.service.errors`)."""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Callable

import numpy as np
from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

import tadp
from tadp.runtime.detector import Detector

from .deps import AppState
from .errors import install_error_handlers
from .metrics import Metrics
from .middleware import install_guard
from .routes import detect_router, health_router, model_router, open_inference_router, viewer_router
from .settings import Settings

__all__ = ["create_app"]


def create_app(settings: Settings | None = None, detector: Detector | None = None,
               open_detector: Callable[[], Detector] | None = None) -> FastAPI:
    """The app. ``detector``: an already loaded model; else ``open_detector`` makes one in the lifespan (by
    default it loads ``settings.model_path``; ``tadp serve --ray`` gives one that runs on Ray replicas)."""
    settings = settings or Settings()
    state = AppState(settings, Metrics())

    def open_local() -> Detector:
        return Detector(settings.model_path, threads=settings.threads, memory_arena=settings.memory_arena,
                        runtime=settings.runtime, precision=settings.precision)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        state.detector = detector or await run_in_threadpool(open_detector or open_local)
        await run_in_threadpool(state.detector.detect,  # warm-up
                                np.zeros((100, state.detector.metadata.columns), np.float32))
        state.ready = True
        yield
        state.ready = False

    app = FastAPI(title="tadp", version=tadp.__version__, lifespan=lifespan,
                  description="LiDAR 3-D object detection from one standard-operator ONNX file, on the CPU.")
    app.state.tadp = state
    install_error_handlers(app, state.metrics)
    install_guard(app, state)
    for router in (health_router, model_router, detect_router, open_inference_router, viewer_router):
        app.include_router(router)
    return app
