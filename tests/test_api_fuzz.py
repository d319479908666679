"""Schema-driven fuzzing of the HTTP API (schemathesis): every operation of the app's own OpenAPI document, every
documented request media type, with generated bodies, parameters and headers. Property: no 5xx, and every
response (status, content type, body) is one the document declares. ``TADP_API_FUZZ_EXAMPLES`` sets the
budget per operation (default 200); derandomized, so CI explores the same requests each time, and the counts
appear in pytest's summary."""

from __future__ import annotations

import os
from collections import Counter

import pytest
import schemathesis
from schemathesis import checks
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from tadp.service.app import create_app
from tadp.service.settings import Settings
from support import FUZZ_REPORT

BUDGET = int(os.environ.get("TADP_API_FUZZ_EXAMPLES", "200"))


@pytest.fixture(scope="module")
def api_schema(shipped_onnx):
    settings_ = Settings(model_path=str(shipped_onnx[0]), threads=1, max_body_bytes=1 << 20, max_points=50_000)
    app = create_app(settings_)
    with TestClient(app):  # runs the lifespan: the session is loaded and warmed before any generated request
        yield schemathesis.openapi.from_asgi("/openapi.json", app)


# The properties: no 5xx, and status, content type, headers and body as the document declares them. Left out:
# schemathesis's positive-data acceptance, since the body's schema (bytes of a media type) admits any bytes and
# only a well-formed cloud is accepted; a refusal must be one of the documented 4xx, which is checked.
CHECKS = [checks.not_a_server_error, checks.status_code_conformance, checks.content_type_conformance,
          checks.response_headers_conformance, checks.response_schema_conformance]
FUZZ = settings(max_examples=BUDGET, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])


# The Open Inference Protocol's routes name the model in the path: generated names only reach the 404 (a few
# examples show it); the served name and version reach the metadata and the infer body's parsing.
SERVED = {"model_name": "tadp_lite_kitti_car", "model_version": "1"}
UNKNOWN_NAME_BUDGET = 20


def test_every_operation_answers_as_documented(api_schema):
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert {(op.method.upper(), op.path) for op in operations} >= {
        ("POST", "/detect"), ("GET", "/healthz"), ("POST", "/v2/models/{model_name}/infer"), ("GET", "/v2")}
    runs = []
    for operation in operations:
        named = "{model_name}" in operation.path
        runs.append((operation, None, min(BUDGET, UNKNOWN_NAME_BUDGET) if named else BUDGET))
        if named:  # with the path fixed, a GET has nothing left to vary
            runs.append((operation, SERVED, BUDGET if operation.method.upper() == "POST" else 3))
    for operation, path_parameters, budget in runs:
        statuses: Counter = Counter()

        @settings(FUZZ, max_examples=budget)
        @given(case=operation.as_strategy())
        def check(case):
            if path_parameters:
                case.path_parameters = {k: path_parameters[k] for k in case.path_parameters}
            response = case.call()
            statuses[f"HTTP {response.status_code}"] += 1
            assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:300])
            case.validate_response(response, checks=CHECKS)

        check()
        path = operation.path
        if path_parameters:
            path = path.replace("{model_name}", path_parameters["model_name"]).replace(
                "{model_version}", path_parameters["model_version"])
        FUZZ_REPORT[f"API {operation.method.upper()} {path}"] = statuses
        if len(operation.body) or any(True for _ in operation.iter_parameters()):  # else one request is all
            assert sum(statuses.values()) >= min(budget, 10), statuses  # the budget really ran
        if path_parameters and operation.path.endswith("/infer"):
            # Generated bodies reach the parsing (400) and get past its checks of name, datatype, rank and columns
            # (413 for a point count over the limit; a few runs also draw a whole valid cloud, 200).
            assert statuses["HTTP 400"] and statuses["HTTP 413"] + statuses["HTTP 200"], statuses
