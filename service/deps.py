"""The app's shared state (settings, metrics, the detector) and the dependencies routes declare: the state, the
detector, the API key."""

from __future__ import annotations

import hmac
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import Depends, Request

from tadp.runtime.detector import Detector

from .errors import ApiError
from .metrics import Metrics
from .settings import Settings
from .uploads import UploadPolicy

__all__ = ["AppState", "get_state", "get_detector", "require_api_key"]


@dataclass
class AppState:
    """One per app: set up in the lifespan, read by every request."""

    settings: Settings
    metrics: Metrics
    detector: Detector | None = None
    ready: bool = False
    in_flight: int = 0  # inferences running (the slots of settings.max_concurrency)
    uploads: UploadPolicy = field(init=False)

    def __post_init__(self):
        self.uploads = UploadPolicy.from_settings(self.settings, self.metrics)

    @asynccontextmanager
    async def inference_slot(self):
        """Hold one of ``max_concurrency`` inference slots, taken once the body is read (so a slow upload never
        holds one); 503 with ``Retry-After`` when all are taken."""
        limit = self.settings.max_concurrency
        if self.in_flight >= limit:
            raise ApiError(503, "busy", f"{limit} inferences in progress; retry shortly", {"Retry-After": "1"})
        self.in_flight += 1
        self.metrics.in_flight.inc()
        try:
            yield
        finally:
            self.in_flight -= 1
            self.metrics.in_flight.dec()


def get_state(request: Request) -> AppState:
    return request.app.state.tadp


def get_detector(state: AppState = Depends(get_state)) -> Detector:
    if not state.ready or state.detector is None:
        raise ApiError(503, "not_ready", "the model is loading", {"Retry-After": "1"})
    return state.detector


def require_api_key(request: Request, state: AppState = Depends(get_state)) -> None:
    """When ``TADP_API_KEY`` is set, the request must carry it in ``X-API-Key`` (compared in constant time)."""
    key = state.settings.api_key
    if key and not hmac.compare_digest(request.headers.get("x-api-key", "").encode(), key.encode()):
        raise ApiError(401, "unauthorized", "missing or wrong X-API-Key")
