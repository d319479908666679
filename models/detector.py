"""The single-stage detector: voxelizer -> sparse backbone -> BEV neck -> head -> decoding."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .box_coder import apply_direction, decode_boxes
from .center_head import CenterMaps, decode_every_location, decode_heatmaps
from .config import DetectorConfig
from .heads import TADH, HeadMaps
from .ops import sparse as spconv
from .sparse_backbone import HeightCompression, VoxelBackBone8x
from .voxelizer import Voxelizer

__all__ = ["SingleStageDetector", "RawDetections"]


@dataclass
class RawDetections:
    """Decoded boxes of one cloud, before NMS.

    Attributes:
        boxes (Tensor[M, 7]): x, y, z, l, w, h, yaw in the LiDAR frame (z at the box centre; metres, radians);
            ``[M, 9]`` with the velocity ``vx, vy`` (m/s) for a CenterPoint head that predicts it.
        scores (Tensor[M]): final scores, descending.
        labels (Tensor[M], int64): index into ``config.class_names``.
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor


class SingleStageDetector(nn.Module):
    """Plain composition of built parts (see :func:`tadp.models.build_model` for the presets).

    ``forward(clouds)`` is the training forward and returns the raw :class:`HeadMaps`; ``predict(points)`` is the
    inference contract the ONNX graph has. The stages are separate methods so an exporter or a parity check can
    expose each one: :meth:`voxelize`, :meth:`bev_map`, :meth:`neck`, :meth:`head`, :meth:`decode_all`,
    :meth:`decode`.
    """

    def __init__(self, config: DetectorConfig, voxelizer: Voxelizer, backbone_3d: VoxelBackBone8x | None,
                 backbone_2d: nn.Module, dense_head: nn.Module, anchors: torch.Tensor, *,
                 vfe: nn.Module | None = None, map_to_bev: nn.Module | None = None):
        """``vfe`` turns the voxelizer's per-voxel features into the sites' features (PointPillars' pillar net;
        None: the voxelizer's means are the features, as OpenPCDet's ``MeanVFE``). ``backbone_3d`` None: no sparse
        convolutions, the sites go straight to ``map_to_bev`` (default :class:`HeightCompression`)."""
        super().__init__()
        self.config = config
        self.voxelizer = voxelizer
        self.vfe = vfe
        self.backbone_3d = backbone_3d
        self.map_to_bev = map_to_bev if map_to_bev is not None else HeightCompression()
        gx, gy, gz = config.voxel.grid_size
        self.sparse_shape = backbone_3d.sparse_shape if backbone_3d is not None else [gz, gy, gx]
        self.backbone_2d = backbone_2d
        self.dense_head = dense_head
        self.register_buffer("anchors", anchors, persistent=False)  # [H * W * A, 7]

    @property
    def num_classes(self) -> int:
        return len(self.config.class_names)

    def voxelize(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (Tensor[N, C]) -> features (Tensor[V, C], or [V, P, F] of a pillar voxelizer),
        coords (Tensor[V, 3] int32, (z, y, x))."""
        return self.voxelizer(points)

    def bev_map(self, features: torch.Tensor, indices: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Voxel features at ``indices [V, 4]`` (batch, z, y, x) -> BEV map ``[B, C * D, H, W]``; at most the
        voxelizer's cap of voxels per sample."""
        if self.vfe is not None:
            features = self.vfe(features)
        cap = getattr(self.voxelizer, "max_voxels", None)
        x = spconv.SparseConvTensor(features, indices, self.sparse_shape, batch_size,
                                    max_sites=None if cap is None else cap * batch_size)
        if self.backbone_3d is not None:
            x = self.backbone_3d(x)
        return self.map_to_bev(x)

    def neck(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """BEV map -> (features for the head, geometric-branch features or None)."""
        out = self.backbone_2d(bev)
        return out if isinstance(out, tuple) else (out, None)

    def head(self, features: torch.Tensor, geometric: torch.Tensor | None, *,
             defer_deformable: bool = False) -> HeadMaps:
        """Neck features -> head maps. ``defer_deformable``: a TADH leaves its deformable box and direction
        convolutions to be sampled only at the anchors :meth:`decode` selects (batch 1); other heads ignore it."""
        if defer_deformable and isinstance(self.dense_head, TADH):
            return self.dense_head(features, geometric, defer_deformable=True)
        return self.dense_head(features, geometric)

    def forward(self, clouds: list[torch.Tensor],
                memory_format: torch.memory_format = torch.contiguous_format) -> HeadMaps:
        """Training forward: a batch of clouds (each ``[N_i, 4]``) -> raw head maps with batch ``len(clouds)``.

        ``memory_format=torch.channels_last`` lays the BEV map out channels-last for the dense 2-D part (with its
        weights converted likewise, what oneDNN's bf16 kernels want); the values are the same."""
        features, indices = [], []
        for b, points in enumerate(clouds):
            f, coords = self.voxelize(points)
            features.append(f)
            indices.append(torch.cat([torch.full_like(coords[:, :1], b), coords], dim=1))
        bev = self.bev_map(torch.cat(features), torch.cat(indices), len(clouds))
        return self.head(*self.neck(bev.contiguous(memory_format=memory_format)))

    def maps_for_points(self, points: torch.Tensor, *, defer_deformable: bool = False) -> HeadMaps:
        """Head maps of one cloud (batch 1), without decoding (``defer_deformable``: see :meth:`head`)."""
        features, coords = self.voxelize(points)
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        return self.head(*self.neck(self.bev_map(features, indices, 1)), defer_deformable=defer_deformable)

    def _per_anchor(self, t: torch.Tensor, k: int) -> torch.Tensor:
        """``[1, A * k, H, W]`` -> ``[H * W * A, k]`` (anchor order: location-major, then anchor)."""
        return t[0].permute(1, 2, 0).reshape(self.anchors.shape[0], k)

    def _scores(self, maps: HeadMaps) -> tuple[torch.Tensor, torch.Tensor]:
        """Final score and label of every anchor: the best class probability, IoU-rectified (CIA-SSD,
        ``p * clamp((iou + 1) / 2, 0, 1) ** power``) when the head predicts IoU."""
        scores, labels = self._per_anchor(maps.cls_probs, self.num_classes).max(dim=1)
        if maps.iou is not None:
            quality = torch.clamp((self._per_anchor(maps.iou, 1)[:, 0] + 1) * 0.5, 0.0, 1.0)
            scores = scores * quality ** self.config.post.iou_power
        return scores, labels

    def _boxes(self, deltas: torch.Tensor, direction_logits: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Residuals ``[K, 7]``, direction logits ``[K, bins]`` and anchors ``[K, 7]`` -> boxes ``[K, 7]``."""
        post = self.config.post
        boxes = decode_boxes(deltas, anchors)
        yaw = apply_direction(boxes[:, 6], direction_logits.argmax(dim=1), post.num_dir_bins, post.dir_offset,
                              post.dir_limit_offset)
        return torch.cat([boxes[:, :6], yaw[:, None]], dim=1)

    def _center_decoding(self) -> dict:
        voxel = self.config.voxel
        return {"config": self.config.head, "voxel_size": voxel.voxel_size, "point_range": voxel.point_range,
                "stride": self.config.feature_map_stride}

    def decode_all(self, maps: HeadMaps) -> RawDetections:
        """Head maps of batch 1 -> a box, final score and label for every anchor (every location of every class
        group, for a CenterPoint head), in anchor order."""
        if isinstance(maps, CenterMaps):
            return RawDetections(*decode_every_location(maps, **self._center_decoding()))
        maps = maps.with_dense_boxes()
        scores, labels = self._scores(maps)
        bins = self.config.post.num_dir_bins
        boxes = self._boxes(self._per_anchor(maps.box, 7), self._per_anchor(maps.dir, bins), self.anchors)
        return RawDetections(boxes, scores, labels)

    def decode(self, maps: HeadMaps) -> RawDetections:
        """Head maps of batch 1 -> the top-K boxes whose final score passes the threshold, best first.

        Only the selected anchors are decoded: their residuals and direction logits are read at their locations
        (``HeadMaps.box_and_dir_at``: gathered from the maps, or a TADH's deferred deformable convolutions
        sampled there alone), so no map is re-laid out whole; the boxes are those of :meth:`decode_all` at the
        same anchors (bit for bit from dense maps; from deferred ones, up to the GEMM's float rounding).

        A CenterPoint head's peaks are decoded per class group (:func:`~.center_head.decode_heatmaps`), the groups
        concatenated in order."""
        post = self.config.post
        if isinstance(maps, CenterMaps):
            return RawDetections(*decode_heatmaps(maps, score_threshold=post.score_threshold,
                                                  **self._center_decoding()))
        scores, labels = self._scores(maps)
        top_scores, top = torch.topk(scores, min(post.pre_nms_top_k, scores.shape[0]))
        keep = torch.nonzero(top_scores >= post.score_threshold).squeeze(1)  # a prefix: scores are sorted
        top = top.index_select(0, keep)
        locations = maps.cls_probs.shape[-2] * maps.cls_probs.shape[-1]
        per_location = self.anchors.shape[0] // locations
        location = top // per_location  # non-negative: plain integer division
        anchor = top - location * per_location
        box_rows, dir_rows = maps.box_and_dir_at(location)  # [K, A * 7], [K, A * bins]

        def of_anchor(rows: torch.Tensor, k: int) -> torch.Tensor:  # [K, A * k] -> [K, k] of each one's anchor
            return rows.gather(1, anchor[:, None] * k + torch.arange(k, device=rows.device))

        boxes = self._boxes(of_anchor(box_rows, 7), of_anchor(dir_rows, post.num_dir_bins),
                            self.anchors.index_select(0, top))
        return RawDetections(boxes, top_scores.index_select(0, keep), labels.index_select(0, top))

    def predict(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (Tensor[N, C]: x, y, z, reflectance (, timestamp)) -> boxes [M, 7], scores [M], labels [M].

        Decoded boxes before NMS, after the score threshold and top-K: exactly the ONNX graph's contract."""
        detections = self.decode(self.maps_for_points(points, defer_deformable=True))
        return detections.boxes, detections.scores, detections.labels
