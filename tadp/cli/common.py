"""What several commands share: defaults, the runtime and precision options, the real frames, the model a command
names, and writing reports."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

__all__ = ["DEFAULT_PRESET", "DEFAULT_ONNX", "OPENPCDET_HELP", "RUNTIMES", "PRECISIONS", "add_runtime_options",
           "probability", "kitti_frames", "default_frame", "default_checkpoint", "model_from_args", "write_reports"]

DEFAULT_PRESET = "tadp_lite_kitti_car"
DEFAULT_ONNX = f"artifacts/{DEFAULT_PRESET}.onnx"
OPENPCDET_HELP = ("an OpenPCDet model config (e.g. cfgs/kitti_models/second.yaml; _BASE_CONFIG_ found beside it or "
                  "above) instead of --preset; --checkpoint is then its .pth (model_state loaded strictly)")
# The runtime's choices (tadp.runtime.detector.RUNTIMES / PRECISIONS, which tests/test_cli.py holds these equal to),
# written here so that building the parser imports no runtime.
RUNTIMES = ("onnxruntime", "openvino")
PRECISIONS = ("f32", "bf16")


def add_runtime_options(parser, default: str | None = "onnxruntime", runtime_help: str | None = None,
                        precision_help: str | None = None) -> None:
    """``--runtime`` and ``--precision`` (``default``: onnxruntime and f32; None: unset, so that settings from the
    environment apply)."""
    parser.add_argument("--runtime", choices=RUNTIMES, default=default, help=runtime_help)
    parser.add_argument("--precision", choices=PRECISIONS, default=None if default is None else "f32",
                        help=precision_help)


def probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def kitti_frames() -> list[str]:
    """The real KITTI frames' velodyne files under ``$TADP_KITTI_DIR``, sorted; none when it is unset."""
    root = os.environ.get("TADP_KITTI_DIR")
    if root and (Path(root) / "velodyne").is_dir():
        return sorted(str(p) for p in (Path(root) / "velodyne").glob("*.bin"))
    return []


def default_frame() -> str | None:
    """KITTI 000008 under ``$TADP_KITTI_DIR``, where it is."""
    root = os.environ.get("TADP_KITTI_DIR")
    frame = Path(root) / "velodyne" / "000008.bin" if root else None
    return str(frame) if frame is not None and frame.exists() else None


def default_checkpoint(preset: str) -> str | None:
    from tadp.models.build import default_checkpoint as shipped

    path = shipped(preset)
    return str(path) if path is not None else None


def model_from_args(args: argparse.Namespace, default_weights: bool = True):
    """The model ``--preset`` or ``--openpcdet-config`` names, with ``--checkpoint`` (a preset falls back to its
    shipped checkpoint when ``default_weights``; ``none``: the fixed-seed initialisation). Returns
    ``(model, name)``; an unusable config or checkpoint ends the command with its reason."""
    from tadp.models.build import CheckpointError, build_model

    checkpoint = args.checkpoint if args.checkpoint != "none" else None
    config_path = getattr(args, "openpcdet_config", None)
    try:
        if config_path is not None:
            from tadp.models.openpcdet import OpenPCDetConfigError, build_model_from_openpcdet

            try:
                return build_model_from_openpcdet(config_path, checkpoint), Path(config_path).stem
            except OpenPCDetConfigError as error:
                raise SystemExit(f"tadp {args.command}: {error}") from None
        if args.checkpoint is None and default_weights:
            checkpoint = default_checkpoint(args.preset)
        return build_model(args.preset, checkpoint), args.preset
    except CheckpointError as error:
        raise SystemExit(f"tadp {args.command}: {error}") from None


def write_reports(*reports: tuple[str | None, str]) -> None:
    """Each ``(path, text)`` whose path is given, its folder made first."""
    for path, text in reports:
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text)


def precision_option(*allowed: str):
    """An argparse ``type`` for ``--precision``: one of ``allowed``, in the one spelling (``f32``, not the old
    ``fp32``, which is still read and says so)."""
    from tadp.core.precision import canonical_precision

    def parse(value: str) -> str:
        value = canonical_precision(value, warn=True)
        if value not in allowed:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(allowed)}")
        return value

    parse.__name__ = "precision"
    return parse
