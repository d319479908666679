"""The service's error shapes and the handlers that produce them: ``{"error": {"code", "message"}}``, and under
``/v2`` the Open Inference Protocol's ``{"error": "message"}`` (the code is still counted in the metrics).

Every rejection is a 4xx with a message that says what was wrong; a 500 carries only the stable code
``internal`` (never a path or a trace) and is counted in the metrics."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from .metrics import Metrics

__all__ = ["ApiError", "ClientGone", "error_response", "error_response_for", "internal_error",
           "install_error_handlers", "CLIENT_CLOSED_REQUEST", "OPEN_INFERENCE_PREFIX", "SHUTDOWN_SCOPE_KEY"]

log = logging.getLogger("tadp.service")
# nginx's status for "the client closed the connection before the answer": nobody reads the response.
CLIENT_CLOSED_REQUEST = 499
# Set in a request's scope by tadp.service.connections when the server cut its upload at shutdown (counted there as
# "shutdown"): the app does not count it again as a client that went away.
SHUTDOWN_SCOPE_KEY = "tadp.cut_at_shutdown"
# The Open Inference Protocol's routes (tadp.service.routes.open_inference), which answer errors in its shape.
OPEN_INFERENCE_PREFIX = "/v2"


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers or {}


class ClientGone(Exception):
    """The client disconnected before its body was read in full."""


def error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def is_open_inference(path: str) -> bool:
    return path == OPEN_INFERENCE_PREFIX or path.startswith(OPEN_INFERENCE_PREFIX + "/")


def error_response_for(request: Request, status: int, code: str, message: str,
                       headers: dict | None = None) -> JSONResponse:
    """The error in the shape of the API ``request`` went to."""
    if is_open_inference(request.url.path):
        return JSONResponse({"error": message}, status_code=status, headers=headers)
    return error_response(status, code, message, headers)


def install_error_handlers(app: FastAPI, metrics: Metrics) -> None:
    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError):
        metrics.errors.labels(exc.code).inc()
        return error_response_for(request, exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(ClientGone)
    async def client_gone(request: Request, exc: ClientGone):
        if request.scope.get(SHUTDOWN_SCOPE_KEY):
            return Response(status_code=503)  # the server answered and closed the connection itself
        metrics.errors.labels("client_disconnect").inc()
        log.info("client %s disconnected during the upload of %s", request.client.host if request.client else "?",
                 request.url.path)
        return Response(status_code=CLIENT_CLOSED_REQUEST)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        fields = "; ".join(f"{'.'.join(str(p) for p in e['loc'][1:])}: {e['msg']}" for e in exc.errors())
        metrics.errors.labels("bad_parameter").inc()
        return error_response_for(request, 422, "bad_parameter", fields or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        return error_response_for(request, exc.status_code, "http_error", str(exc.detail))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):  # the last resort: see internal_error
        return internal_error(request, exc, metrics)


def internal_error(request: Request, exc: Exception, metrics: Metrics) -> JSONResponse:
    """The 500 of an unexpected failure: counted, logged in one line, never a path or a trace in the body.

    The guard middleware answers with it for any route, so the exception stops there. Left to Starlette's
    outermost handler it would be re-raised after the response, and uvicorn would then drop the connection: a
    keep-alive client's next request would fail with a reset."""
    metrics.errors.labels("internal").inc()
    log.error("internal error on %s: %s: %s", request.url.path, type(exc).__name__,
              (str(exc).strip().splitlines() or [""])[0][:500])
    return error_response_for(request, 500, "internal", "internal error")
