"""The app's shared state (settings, metrics, the detector) and the dependencies routes declare: the state, the
detector, the API key."""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from fastapi import Depends, Request

from tadp.runtime.detector import Detector

from .errors import ApiError
from .metrics import Metrics
from .settings import Settings

__all__ = ["AppState", "get_state", "get_detector", "require_api_key"]


@dataclass
class AppState:
    """One per app: set up in the lifespan, read by every request."""

    settings: Settings
    metrics: Metrics
    detector: Detector | None = None
    ready: bool = False
    in_flight: int = 0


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
