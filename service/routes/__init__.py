"""The HTTP API's routers, one module per resource."""

from .detect import router as detect_router
from .health import router as health_router
from .model import router as model_router
from .open_inference import router as open_inference_router
from .viewer import router as viewer_router

__all__ = ["detect_router", "health_router", "model_router", "open_inference_router", "viewer_router"]
