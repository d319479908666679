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
    max_concurrency: int = Field(4, ge=1, description="detect requests at once; more get 503 with Retry-After")
    api_key: str | None = Field(None, description="when set, /detect and /v1/model need header X-API-Key")
    graceful_shutdown_s: float = Field(30.0, ge=0, description="time in-flight requests get to finish on stop")
    memory_arena: bool = Field(False, description="onnxruntime's CPU memory arena: off returns each request's "
                               "buffers, so the resident memory follows the load instead of the largest cloud seen")

    @model_validator(mode="after")
    def _runtime_supports_precision(self) -> "Settings":
        if self.runtime == "onnxruntime" and self.precision != "f32":
            raise ValueError(f"precision {self.precision} needs runtime openvino (onnxruntime runs this graph in f32)")
        return self
