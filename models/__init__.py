"""The PyTorch model: configuration, presets, parts and the detector. ``build_model`` is the entry point."""

from .build import CheckpointError, build_model, default_checkpoint, load_checkpoint
from .config import PRESETS, DetectorConfig, preset
from .detector import RawDetections, SingleStageDetector

__all__ = ["build_model", "load_checkpoint", "default_checkpoint", "CheckpointError", "DetectorConfig", "preset",
           "PRESETS", "SingleStageDetector", "RawDetections"]
