"""Liveness, readiness and Prometheus metrics (never behind the API key or the concurrency limit)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import AppState, get_state
from ..errors import error_response
from ..schemas import ErrorResponse, Health

router = APIRouter()


@router.get("/healthz", response_model=Health, summary="the process is alive")
async def healthz():
    return Health(status="ok")


@router.get("/readyz", response_model=Health, responses={503: {"model": ErrorResponse}},
            summary="the model is loaded and warmed up")
async def readyz(state: AppState = Depends(get_state)):
    if not state.ready:
        return error_response(503, "not_ready", "the model is loading")
    return Health(status="ready")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def prometheus(state: AppState = Depends(get_state)):
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
