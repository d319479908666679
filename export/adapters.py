"""Export adapters: thin modules around a :class:`~tadp.models.Detector` that fix the graph's interface.

The model is never modified; each adapter only calls its public stage methods."""

from __future__ import annotations

import torch
from torch import nn

from tadp.models import Detector

__all__ = ["PredictAdapter", "StagesAdapter"]


class PredictAdapter(nn.Module):
    """``points [N, 4] -> boxes [M, 7], scores [M], labels [M]``: the production graph."""

    def __init__(self, model: Detector):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor):
        return self.model.predict(points)


class StagesAdapter(nn.Module):
    """The production outputs followed by every stage's tensor (``runtime.contract.STAGE_OUTPUTS``), so the
    parity check can localise a difference: up to the head maps, then the box, score and label of every anchor
    (no selection, so near-equal scores cannot reorder anything). Models without an IoU branch output an empty
    ``iou_maps``."""

    def __init__(self, model: Detector):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor):
        model = self.model
        features, coords = model.voxelize(points)
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        bev = model.bev_map(features, indices, 1)
        neck, geometric = model.neck(bev)
        maps = model.head(neck, geometric)
        detections = model.decode(maps)
        every = model.decode_all(maps)
        iou = maps.iou if maps.iou is not None else maps.cls_probs.new_zeros(0)
        return (detections.boxes, detections.scores, detections.labels, features, coords, bev, neck,
                maps.cls_probs, maps.box, maps.dir, iou, every.boxes, every.scores, every.labels)
