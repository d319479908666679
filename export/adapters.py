"""Export adapters: thin modules around a :class:`~tadp.models.SingleStageDetector` that fix the graph's interface.

The model is never modified; each adapter only calls its public stage methods."""

from __future__ import annotations

import torch
from torch import nn

from tadp.core.stages import STAGE_OUTPUTS
from tadp.models import SingleStageDetector
from tadp.models.heads import HeadMaps

__all__ = ["PredictAdapter", "StagesAdapter"]


class PredictAdapter(nn.Module):
    """``points [N, 4] -> boxes [M, 7], scores [M], labels [M]``: the production graph."""

    def __init__(self, model: SingleStageDetector):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor):
        return self.model.predict(points)


class StagesAdapter(nn.Module):
    """The production outputs followed by every stage's tensor (``tadp.core.stages.STAGE_OUTPUTS``), so the
    parity check can localise a difference: up to the head maps, then the box, score and label of every anchor
    (no selection, so near-equal scores cannot reorder anything). Models without an IoU branch output an empty
    ``iou_maps``."""

    def __init__(self, model: SingleStageDetector):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor):
        model = self.model
        features, coords = model.voxelize(points)
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        bev = model.bev_map(features, indices, 1)
        neck, geometric = model.neck(bev)
        # The production outputs as predict() computes them (a TADH's deformable convolutions sampled at the
        # decoded anchors only), the stage tensors from the same maps made dense.
        deferred = model.head(neck, geometric, defer_deformable=True)
        detections = model.decode(deferred)
        maps = deferred.with_dense_boxes() if isinstance(deferred, HeadMaps) else deferred  # CenterMaps defer nothing
        every = model.decode_all(maps)
        iou = maps.iou if maps.iou is not None else maps.cls_probs.new_zeros(0)
        by_name = {"voxel_features": features, "voxel_coords": coords, "bev_map": bev, "neck_features": neck,
                   "cls_probs": maps.cls_probs, "box_maps": maps.box, "dir_maps": maps.dir, "iou_maps": iou,
                   "anchor_boxes": every.boxes, "anchor_scores": every.scores, "anchor_labels": every.labels}
        return (detections.boxes, detections.scores, detections.labels, *(by_name[n] for n in STAGE_OUTPUTS))
