"""Service settings, from environment variables prefixed ``TADP_`` (pydantic-settings)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TADP_", extra="ignore")

    model_path: str = Field("artifacts/tadp_lite_kitti_car.onnx", description="the ONNX file to serve")
    host: str = "127.0.0.1"
    port: int = 8000
    threads: int = Field(2, ge=1, description="inference threads")
    runtime: Literal["onnxruntime", "openvino"] = Field(
        "onnxruntime", description="the runtime that runs the file (openvino: the optional extra)")
    precision: Literal["f32", "bf16"] = Field(
        "f32", description="floating-point arithmetic; bf16 (AMX) with runtime openvino only")
    max_body_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="request body limit, checked while reading")
    max_points: int = Field(2_000_000, ge=1, description="points per request")
    max_concurrency: int = Field(4, ge=1, description="inferences at once (a slot is taken once the body is read); "
                                 "more get 503 with Retry-After")
    # Slow and idle clients: every wait on a client is bounded (docs: "Slow and hostile clients").
    header_timeout_s: float = Field(10.0, gt=0, description="a request's line and headers must arrive within this "
                                    "of the connection's start or of the previous response; else 408 and closed "
                                    "(an idle new connection: closed)")
    keep_alive_timeout_s: float = Field(5.0, gt=0, description="an idle keep-alive connection is closed after this")
    body_timeout_s: float = Field(10.0, gt=0, description="a body's first allowance of time; past its deadline: 408 "
                                  "and the connection closed")
    body_min_rate_bytes_s: int = Field(65536, ge=1, description="each this many bytes of body received extend its "
                                       "deadline by one second (a minimum average rate, as Apache's mod_reqtimeout)")
    body_idle_timeout_s: float = Field(10.0, gt=0, description="no byte of the body for this long: 408")
    max_uploads: int = Field(64, ge=1, description="bodies being read at once; more get 503 with Retry-After")
    upload_memory_bytes: int = Field(1 << 30, ge=1024, description="what the bodies being read may hold together: "
                                     "each reserves its Content-Length (max_body_bytes when it has none or is gzip); "
                                     "past it, 503 with Retry-After")
    max_connections: int = Field(1000, ge=1, description="open connections (uvicorn's limit_concurrency): a request "
                                 "on a connection past it gets 503")
    api_key: str | None = Field(None, description="when set, /detect and /v1/model need header X-API-Key")
    graceful_shutdown_s: float = Field(30.0, ge=0, description="time in-flight requests get to finish on stop")
    memory_arena: bool = Field(False, description="onnxruntime's CPU memory arena: off returns each request's "
                               "buffers, so the resident memory follows the load instead of the largest cloud seen")

    @model_validator(mode="after")
    def _one_upload_fits_the_budget(self) -> "Settings":
        if self.upload_memory_bytes < self.max_body_bytes:
            raise ValueError(f"upload_memory_bytes {self.upload_memory_bytes} is below max_body_bytes "
                             f"{self.max_body_bytes}: a body of the largest size could never be read")
        return self

    @model_validator(mode="after")
    def _runtime_supports_precision(self) -> "Settings":
        if self.runtime == "onnxruntime" and self.precision != "f32":
            raise ValueError(f"precision {self.precision} needs runtime openvino (onnxruntime runs this graph in f32)")
        return self
