"""``tadp serve``: the HTTP service of one file, on uvicorn or on Ray Serve replicas. The file is checked before
the port is bound; a fault is said in one line and the command exits 2."""

from __future__ import annotations

import argparse
import sys

from .common import DEFAULT_ONNX, DEFAULT_PRESET, add_runtime_options, default_checkpoint

__all__ = ["register", "Refusal", "load_for_serving"]


class Refusal(Exception):
    """A start-up fault said in one line (what and where); ``tadp serve`` exits 2 with it."""


def load_for_serving(settings, explicit_path: bool):
    """The checked Detector for ``settings.model_path``, or a :class:`Refusal` that says what is wrong."""
    from pathlib import Path

    from tadp.runtime.contract import ContractError
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import OpenVinoCompileError

    path = Path(settings.model_path)
    if not path.exists():
        if explicit_path or settings.model_path != DEFAULT_ONNX:
            raise Refusal(f"no such file: {path}; make one with `make export` or `tadp export --preset NAME "
                           f"--out {path}`")
        print(f"{path} is missing: exporting {DEFAULT_PRESET} first (make export)", file=sys.stderr)
        from tadp.export.files import export_file
        from tadp.models import build_model

        checkpoint = default_checkpoint(DEFAULT_PRESET)
        for report in export_file(build_model(DEFAULT_PRESET, checkpoint), path, checkpoint=checkpoint):
            print(report.summary(), file=sys.stderr)
    if path.is_dir():
        raise Refusal(f"{path} is a folder, not an ONNX file")
    try:
        return Detector(path, threads=settings.threads, memory_arena=settings.memory_arena,
                        runtime=settings.runtime, precision=settings.precision)
    except ContractError as error:
        raise Refusal(f"{path} is not a tadp detector: its interface breaks the contract ({error})") from error
    except ImportError as error:  # runtime openvino without the extra installed
        raise Refusal(str(error)) from error
    except OpenVinoCompileError as error:  # a readable file OpenVINO cannot run at this precision on this CPU
        raise Refusal(str(error)) from error
    except OSError as error:
        raise Refusal(f"cannot read {path}: {error.strerror or error}") from error
    except Exception as error:  # onnxruntime's own errors (InvalidProtobuf, Fail, ...) and metadata errors
        first_line = (str(error).strip().splitlines() or [""])[0][:300]
        raise Refusal(f"cannot load {path} as an ONNX model ({type(error).__name__}: {first_line})") from error


def _serve(args: argparse.Namespace) -> int:
    import logging
    import os

    from tadp.service.settings import Settings

    overrides = {k: v for k, v in (("model_path", args.onnx), ("host", args.host), ("port", args.port),
                                   ("threads", args.threads), ("runtime", args.runtime),
                                   ("precision", args.precision)) if v is not None}
    try:
        settings = Settings(**overrides)
        if not settings.memory_arena:
            from tadp.service.memory import return_large_buffers_to_the_os

            return_large_buffers_to_the_os()
        detector = load_for_serving(settings, explicit_path=args.onnx is not None)
    except (Refusal, ValueError) as error:  # pydantic's ValidationError is a ValueError
        if args.debug:
            raise
        message = str(error) if isinstance(error, Refusal) else "invalid setting: " + " ".join(str(error).split())
        print(f"tadp serve: {message}", file=sys.stderr)
        return 2
    if args.ray:  # the file was checked here; the replicas open their own copies
        del detector
        return _serve_on_ray(args, settings)
    import uvicorn

    from tadp.service.app import create_app

    level = "debug" if args.debug else os.environ.get("TADP_LOG", "info")
    logging.basicConfig(level=level.upper(), format="%(levelname)s %(name)s: %(message)s")
    from tadp.service.connections import bounded_protocol

    app = create_app(settings, detector)
    errors = app.state.tadp.metrics.errors
    protocol = bounded_protocol(settings.header_timeout_s, errors.labels("header_timeout").inc,
                                errors.labels("shutdown").inc)
    uvicorn.run(app, host=settings.host, port=settings.port, http=protocol,
                timeout_graceful_shutdown=settings.graceful_shutdown_s, timeout_keep_alive=settings.keep_alive_timeout_s,
                limit_concurrency=settings.max_connections, log_level=level)
    return 0


def _serve_on_ray(args: argparse.Namespace, settings) -> int:
    try:
        from tadp.service.ray_serve import ClusterTooSmall, ScaleOut, serve_on_ray
    except ImportError as error:
        print(f"tadp serve: --ray needs Ray Serve: pip install 'tadp[ray]' ({error})", file=sys.stderr)
        return 2
    try:
        scale = ScaleOut(replicas=args.replicas, min_replicas=args.min_replicas, max_replicas=args.max_replicas)
    except ValueError as error:
        print(f"tadp serve: {error}", file=sys.stderr)
        return 2

    def ready(url: str) -> None:
        count = (f"{scale.min_replicas}-{scale.max_replicas} (autoscaling)" if scale.autoscaling
                 else str(scale.replicas))
        print(f"tadp serve: {count} model replicas x {settings.threads} thread(s) on Ray, at {url}", file=sys.stderr,
              flush=True)

    try:
        serve_on_ray(settings, scale, address=args.address, debug=args.debug, on_ready=ready)
    except (ClusterTooSmall, ConnectionError) as error:
        if args.debug:
            raise
        print(f"tadp serve: {error}", file=sys.stderr)
        return 2
    return 0


def register(commands) -> None:

    serve = commands.add_parser("serve", help="serve POST /detect over HTTP (settings also from TADP_* env vars)")
    serve.add_argument("--onnx", default=None, help=f"default: {DEFAULT_ONNX} (exported first if missing)")
    serve.add_argument("--host", default=None, help="default 127.0.0.1")
    serve.add_argument("--port", type=int, default=None, help="default 8000")
    serve.add_argument("--threads", type=int, default=None, help="inference threads (default 2)")
    add_runtime_options(serve, default=None,
                        runtime_help="default onnxruntime; openvino needs the extra (pip install 'tadp[openvino]')",
                        precision_help="default f32; bf16 (AMX) with --runtime openvino")
    serve.add_argument("--debug", action="store_true", help="debug logging, and a traceback for start-up faults")
    scale = serve.add_argument_group("scale-out on Ray Serve (the optional extra: pip install 'tadp[ray]')")
    scale.add_argument("--ray", action="store_true",
                       help="serve from Ray Serve replicas, each with its own session of --threads threads")
    scale.add_argument("--replicas", type=int, default=2, help="model replicas (default 2)")
    scale.add_argument("--min-replicas", type=int, default=None, help="autoscale from this many (with --max-replicas)")
    scale.add_argument("--max-replicas", type=int, default=None, help="autoscale up to this many")
    scale.add_argument("--address", default=None,
                       help="an existing Ray cluster (auto, HOST:6379 or ray://HOST:10001); default: a local one")
    serve.set_defaults(run=_serve)
