"""The PyTorch model as a backend of the shared inference pipeline (:mod:`tadp.core.pipeline`): the reference
to compare the ONNX file against on a user's own clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tadp.core.pipeline import Pipeline, PostProcessing, with_recorded_choices
from tadp.core.points import as_points

from .build import build_model, default_checkpoint, describe_weights
from .detector import SingleStageDetector

__all__ = ["TorchBackend", "torch_pipeline"]


class TorchBackend:
    """``SingleStageDetector.predict`` behind the :class:`~tadp.core.pipeline.Backend` interface.

    ``weights`` says which weights ran, in the words ``tadp export`` writes into a file's metadata; ``recorded``:
    the checkpoint's metadata, whose operating threshold and score map apply as a file exported from it applies
    them."""

    name = "torch"

    def __init__(self, model: SingleStageDetector, weights: str, recorded: dict[str, str] | None = None):
        self.model = model.eval()
        self.weights = weights
        post = model.config.post
        self.post = with_recorded_choices(PostProcessing(tuple(model.config.class_names), post.score_threshold,
                                                         post.nms_iou, post.max_detections, model.config.nms_groups),
                                          recorded or {})
        self.columns = model.config.point_features
        self.point_columns = model.config.point_columns

    @torch.no_grad()
    def raw(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        boxes, scores, labels = self.model.predict(torch.from_numpy(as_points(points, self.columns)))
        return boxes.numpy(), scores.numpy(), labels.numpy()


def torch_pipeline(preset: str, checkpoint: str | Path | None = None, *, untrained: bool = False,
                   openpcdet_config: str | Path | None = None) -> Pipeline:
    """The preset with its weights: ``checkpoint``, else the shipped default (as ``tadp export`` picks it), else
    (or with ``untrained``) the fixed-seed initialisation. With ``openpcdet_config`` the model is that OpenPCDet
    config's instead of the preset's, with ``checkpoint`` (its ``.pth``) or the fixed-seed initialisation."""
    if openpcdet_config is not None:
        from .openpcdet import build_model_from_openpcdet

        return Pipeline(TorchBackend(build_model_from_openpcdet(openpcdet_config, checkpoint),
                                     describe_weights(checkpoint)))
    if checkpoint is None and not untrained:
        checkpoint = default_checkpoint(preset)
    model = build_model(preset, checkpoint)
    return Pipeline(TorchBackend(model, describe_weights(checkpoint), _checkpoint_metadata(checkpoint)))


def _checkpoint_metadata(checkpoint: str | Path | None) -> dict[str, str]:
    if checkpoint is None or Path(checkpoint).suffix != ".safetensors":
        return {}
    from safetensors import safe_open

    with safe_open(str(checkpoint), "pt") as f:
        return dict(f.metadata() or {})
