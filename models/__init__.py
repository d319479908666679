"""The PyTorch model: configuration, presets, parts and the detector. ``build_model`` is the entry point."""

from .build import CheckpointError, build_model, load_checkpoint
from .config import PRESETS, DetectorConfig, preset
from .detector import Detections, Detector

__all__ = ["build_model", "load_checkpoint", "CheckpointError", "DetectorConfig", "preset", "PRESETS",
           "Detector", "Detections"]
