"""``POST /detect`` on a Ray cluster: N model replicas behind the same HTTP app (``tadp serve --ray``).

Two Ray Serve deployments make one application:

- ``tadp-model``: :class:`ModelReplica`, each replica its own onnxruntime (or OpenVINO) session with
  ``threads`` intra-op threads and as many Ray CPUs reserved. A fixed count (``replicas``) or autoscaling
  bounds (``min_replicas`` .. ``max_replicas``). One detection at a time per replica (more would only share
  its threads), with one more request waiting in the replica; the rest wait in Serve's queue.
- ``tadp-http``: the very app of :func:`tadp.service.app.create_app` (routes, body formats, limits, errors,
  metrics, API key), built in the replica with a :class:`RemoteDetector` in place of the local one, so a client
  cannot tell the two services apart. It decodes bodies and holds no model, so it reserves no CPU.

The model's bytes travel inside the application, not as a path, so the replicas need no shared filesystem on an
existing cluster. A replica that dies mid-request (killed, out of memory) fails only the requests it was running:
they get a JSON 503 ``replica_unavailable`` with ``Retry-After`` and succeed when retried, while Serve starts a
replacement.

This module imports Ray: it is loaded by ``tadp serve --ray`` only (the optional ``ray`` extra)."""

from __future__ import annotations

import asyncio
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from ray import serve
from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError
from ray.serve.exceptions import BackPressureError
from ray.serve.handle import DeploymentHandle

from tadp.core.pipeline import DetectionResult
from tadp.runtime.detector import Detector, ServedModel
from tadp.runtime.metadata import ModelMetadata

from .app import create_app
from .errors import ApiError
from .settings import Settings

__all__ = ["ScaleOut", "ModelReplica", "RemoteDetector", "HttpIngress", "build_application", "APP_NAME",
           "MODEL_DEPLOYMENT", "HTTP_DEPLOYMENT"]

APP_NAME = "tadp"
MODEL_DEPLOYMENT = "tadp-model"
HTTP_DEPLOYMENT = "tadp-http"
# One running, one waiting inside the replica: with a single slot, Serve's router finds every replica full
# and backs off before retrying, which left the replicas idle between requests (2.9 against 3.9 requests/s).
REQUESTS_PER_REPLICA = 2


@dataclass(frozen=True)
class ScaleOut:
    """How many model replicas: ``replicas`` fixed, or autoscaling between ``min_replicas`` and ``max_replicas``
    (both set) on ``target_ongoing_requests`` per replica."""

    replicas: int = 2
    min_replicas: int | None = None
    max_replicas: int | None = None
    target_ongoing_requests: float = 1.0

    def __post_init__(self):
        if (self.min_replicas is None) != (self.max_replicas is None):
            raise ValueError("autoscaling needs both min_replicas and max_replicas")
        if self.autoscaling:
            if not 1 <= self.min_replicas <= self.max_replicas:
                raise ValueError(f"need 1 <= min_replicas <= max_replicas, got {self.min_replicas} and "
                                 f"{self.max_replicas}")
        elif self.replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {self.replicas}")

    @property
    def autoscaling(self) -> bool:
        return self.min_replicas is not None

    @property
    def fewest(self) -> int:
        """The replicas that must fit on the cluster for the service to start."""
        return self.min_replicas if self.autoscaling else self.replicas

    def deployment_options(self) -> dict:
        if self.autoscaling:
            return {"autoscaling_config": {"min_replicas": self.min_replicas, "max_replicas": self.max_replicas,
                                           "initial_replicas": self.min_replicas,
                                           "target_ongoing_requests": self.target_ongoing_requests}}
        return {"num_replicas": self.replicas}


class ModelReplica:
    """One replica of the model: the file written to a private folder and opened with the service's settings.

    Args:
        name: the file's name (what ``GET /v1/model`` reports). model: its bytes. settings: the service's
        settings as a dict (threads, runtime, precision, memory arena)."""

    def __init__(self, name: str, model: bytes, settings: dict):
        config = Settings(**settings)
        self._folder = tempfile.TemporaryDirectory(prefix="tadp-replica-")
        path = Path(self._folder.name) / name
        path.write_bytes(model)
        if not config.memory_arena:
            from .memory import return_large_buffers_to_the_os

            return_large_buffers_to_the_os()
        self.detector = Detector(path, threads=config.threads, memory_arena=config.memory_arena,
                                 runtime=config.runtime, precision=config.precision)
        self.detector.detect(np.zeros((100, self.detector.metadata.columns), np.float32))  # warm-up before ready
        self._one_at_a_time = asyncio.Lock()

    def describe(self) -> dict:
        """What the HTTP app needs to answer like a local detector."""
        backend = self.detector.backend
        return {"name": self.detector.path.name, "sha256": self.detector.sha256, "runtime": self.detector.runtime,
                "precision": getattr(backend, "precision", "f32"), "props": dict(self.detector.metadata.raw)}

    async def detect(self, points: np.ndarray, score_threshold: float | None, nms_iou: float | None,
                     max_detections: int | None) -> DetectionResult:
        # In a thread, so the replica still answers Serve's health checks during a long cloud; one at a time, so
        # the next request waits here, ready to start, rather than in the router's back-off.
        async with self._one_at_a_time:
            return await asyncio.to_thread(self.detector.detect, points, score_threshold, nms_iou, max_detections)


class _RemoteModel:
    """The backend attributes the HTTP app reads (metadata, path, sha256, runtime, precision), from a replica;
    it has no ``raw``: :class:`RemoteDetector` runs whole detections there."""

    def __init__(self, described: dict):
        self.metadata = ModelMetadata.from_props(described["props"])
        self.post = self.metadata.post
        self.path = Path(described["name"])
        self.sha256 = described["sha256"]
        self.name = described["runtime"]
        self.precision = described["precision"]


class RemoteDetector(ServedModel):
    """A :class:`tadp.runtime.detector.Detector` whose detections run on the ``tadp-model`` replicas.

    Blocking calls: the app runs them in its worker threads, as it does local inference. A replica lost during
    the request (its process killed or unreachable) is an :class:`ApiError` 503 ``replica_unavailable``; Serve's
    queue being full is 503 ``busy``; an error raised by the model itself is re-raised as its own type, so the
    app answers it as it would locally."""

    def __init__(self, handle: DeploymentHandle):
        self._handle = handle
        described = self._call(handle.describe)
        super().__init__(_RemoteModel(described))

    def detect(self, points, score_threshold: float | None = None, nms_iou: float | None = None,
               max_detections: int | None = None) -> DetectionResult:
        return self._call(self._handle.detect, np.asarray(points), score_threshold, nms_iou, max_detections)

    @staticmethod
    def _call(method, *args):
        try:
            return method.remote(*args).result()
        except RayTaskError as error:  # raised by the replica's own code: the app maps it as it would locally
            raise error.as_instanceof_cause() from None
        except (RayActorError, ActorUnavailableError):
            raise ApiError(503, "replica_unavailable", "the model replica running this request stopped before "
                           "it answered; retry (another replica takes it)", {"Retry-After": "1"}) from None
        except BackPressureError:
            raise ApiError(503, "busy", "every model replica is busy and the queue is full; retry shortly",
                           {"Retry-After": "1"}) from None


@serve.ingress()
class HttpIngress:
    """The HTTP app of the single-process service, in a Serve replica, detecting through ``model``."""

    def __init__(self, model: DeploymentHandle, settings: dict):
        self._model = model
        self._settings = Settings(**settings)

    def __serve_build_asgi_app__(self):
        return create_app(self._settings, open_detector=lambda: RemoteDetector(self._model))


def build_application(settings: Settings, scale: ScaleOut):
    """The Serve application for ``settings.model_path`` (read here, sent with the application)."""
    path = Path(settings.model_path)
    model = path.read_bytes()
    config = settings.model_dump()
    model_deployment = serve.deployment(
        ModelReplica, name=MODEL_DEPLOYMENT, max_ongoing_requests=REQUESTS_PER_REPLICA,
        ray_actor_options={"num_cpus": settings.threads},
        graceful_shutdown_timeout_s=settings.graceful_shutdown_s, **scale.deployment_options())
    http_deployment = serve.deployment(
        HttpIngress, name=HTTP_DEPLOYMENT, num_replicas=1, ray_actor_options={"num_cpus": 0},
        # The app's own limit answers "busy" with its JSON body; Serve's must never be met first.
        max_ongoing_requests=max(settings.max_concurrency * 4, 100),
        graceful_shutdown_timeout_s=settings.graceful_shutdown_s)
    return http_deployment.bind(model_deployment.bind(path.name, model, config), config)


class ClusterTooSmall(RuntimeError):
    """The cluster has fewer CPUs than the replicas reserve."""


def serve_on_ray(settings: Settings, scale: ScaleOut, address: str | None = None, debug: bool = False,
                 on_ready=None) -> None:
    """Deploy the application and serve until SIGTERM or SIGINT, then drain and remove it.

    ``address``: an existing cluster (``ray://host:10001``, ``host:6379`` or ``auto``); None starts a new local
    one on this machine (even where another runs), shut down on exit. ``on_ready``: called with the URL once
    every replica is up.
    Raises:
        ClusterTooSmall: the cluster cannot fit ``scale.fewest`` replicas of ``settings.threads`` CPUs.
        ConnectionError: ``address`` is not reachable (Ray's own error)."""
    import signal
    import threading

    import ray

    ray.init(address=address or "local", include_dashboard=False, log_to_driver=debug,
             logging_level="DEBUG" if debug else "WARNING")
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if scale.fewest * settings.threads > cpus:
            raise ClusterTooSmall(f"{scale.fewest} replica(s) x {settings.threads} thread(s) reserve "
                                  f"{scale.fewest * settings.threads} CPUs; the cluster has {cpus:g} (use --threads "
                                  f"or fewer replicas)")
        serve.start(http_options={"host": settings.host, "port": settings.port})
        serve.run(build_application(settings, scale), name=APP_NAME, route_prefix="/", blocking=False,
                  logging_config={"enable_access_log": debug, "log_level": "DEBUG" if debug else "WARNING"})
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        if on_ready is not None:
            on_ready(f"http://{settings.host}:{settings.port}")
        stop.wait()
        serve.delete(APP_NAME)  # drains: in-flight requests get graceful_shutdown_s to finish
    finally:
        if address is None:
            serve.shutdown()
        ray.shutdown()
