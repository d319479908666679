"""Detection heads. Both return :class:`HeadMaps`: per-anchor maps in ``[B, A * k, H, W]`` layout."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .config import TADHConfig
from .layers import log_sigmoid
from .ops.deform_conv import DeformConv2d

__all__ = ["HeadMaps", "DeferredDeformation", "AnchorHeadSingle", "TADH"]

_PRIOR = 0.01  # initial foreground probability (focal-loss prior, as OpenPCDet and RetinaNet)


@dataclass
class DeferredDeformation:
    """TADH's two deformable convolutions (Algorithm 1's box and direction), their inputs computed and their
    sampling left for later, so that decoding evaluates them only at the locations it decodes: on KITTI's
    200 x 176 map that is a few hundred of 35,200 locations, and the dense sampling is the head's largest node.

    Attributes:
        box_input (Tensor[1, A * 7, H, W]): ``P_box``. dir_input (Tensor[1, A * bins, H, W]): ``P_dir``.
        offsets (Tensor[1, 18, H, W]): ``D_box``, ``(dy, dx)`` of the 3 x 3 taps, driving both.
        box_conv, dir_conv (DeformConv2d): the head's ``deform_box`` and ``deform_dir``.
    """

    box_input: torch.Tensor
    dir_input: torch.Tensor
    offsets: torch.Tensor
    box_conv: DeformConv2d
    dir_conv: DeformConv2d

    def dense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Box residuals ``[1, A * 7, H, W]`` and direction logits ``[1, A * bins, H, W]`` everywhere."""
        return _float32(self.box_conv(self.box_input, self.offsets), self.dir_conv(self.dir_input, self.offsets))

    def at(self, locations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The same at the flat locations ``[K]`` only: ``[K, A * 7]`` and ``[K, A * bins]``."""
        return _float32(self.box_conv.at(self.box_input, self.offsets, locations),
                        self.dir_conv.at(self.dir_input, self.offsets, locations))


@dataclass
class HeadMaps:
    """Raw head outputs, anchor-major channels (channel ``a * k + j`` is value ``j`` of anchor ``a``).

    Attributes:
        cls_probs (Tensor[B, A * C, H, W]): class probabilities in [0, 1].
        box (Tensor[B, A * 7, H, W] | None): box residuals against the anchors; None where ``deferred`` holds them.
        dir (Tensor[B, A * bins, H, W] | None): direction-bin logits; None where ``deferred`` holds them.
        iou (Tensor[B, A, H, W] | None): predicted IoU in [-1, 1] scale (``2 * IoU - 1``), or None.
        deferred (DeferredDeformation | None): box and direction still to be sampled (batch 1), from
            ``TADH(..., defer_deformable=True)``.
    """

    cls_probs: torch.Tensor
    box: torch.Tensor | None
    dir: torch.Tensor | None
    iou: torch.Tensor | None = None
    deferred: DeferredDeformation | None = None

    def __post_init__(self) -> None:
        if (self.box is None or self.dir is None) and self.deferred is None:
            raise ValueError("HeadMaps needs the box and direction maps, or a DeferredDeformation to compute them")

    def with_dense_boxes(self) -> "HeadMaps":
        """These maps with ``box`` and ``dir`` computed everywhere (itself when they are)."""
        if self.box is not None and self.dir is not None:
            return self
        box, direction = self.deferred.dense()
        return HeadMaps(self.cls_probs, box, direction, self.iou)

    def box_and_dir_at(self, locations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Box residuals ``[K, A * 7]`` and direction logits ``[K, A * bins]`` of a batch of one at the flat
        locations ``[K]`` (``row * W + column``), read from the maps or sampled only there."""
        if self.box is None or self.dir is None:
            return self.deferred.at(locations)
        return tuple(t[0].reshape(t.shape[1], -1).index_select(1, locations).t() for t in (self.box, self.dir))


def _float32(*maps: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The head's raw maps at least float32. Under bf16 autocast (training) the convolutions return bfloat16,
    whose 8-bit mantissa rounds a probability of 1 - 1e-6 to 1 and the focal loss to infinity; the final
    sigmoids, the deformable sampling offsets and the losses are computed in float32. A float32 (export) or
    float64 (reference tests) graph is unchanged: the dtype is known at trace time, so no cast is recorded."""
    return tuple(m.float() if m.dtype in (torch.bfloat16, torch.float16) else m for m in maps)


class AnchorHeadSingle(nn.Module):
    """SECOND's head: 1x1 convs ``conv_cls``, ``conv_box``, ``conv_dir_cls`` (OpenPCDet names)."""

    def __init__(self, in_channels: int, num_anchors: int, num_classes: int, num_dir_bins: int):
        super().__init__()
        self.conv_cls = nn.Conv2d(in_channels, num_anchors * num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, num_anchors * 7, 1)
        self.conv_dir_cls = nn.Conv2d(in_channels, num_anchors * num_dir_bins, 1)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - _PRIOR) / _PRIOR))
        nn.init.normal_(self.conv_box.weight, std=0.001)

    def forward(self, x: torch.Tensor, geometric: torch.Tensor | None = None) -> HeadMaps:
        cls, box, direction = _float32(self.conv_cls(x), self.conv_box(x), self.conv_dir_cls(x))
        return HeadMaps(torch.sigmoid(cls), box, direction)


class TADH(nn.Module):
    """Task-aware deformable head (the paper's Sec. III-C and Algorithm 1).

    * Prediction line: 1x1 convs give the plain ``P_cls, P_box, P_dir, P_iou``.
    * P-Stack: ``X_k = BN(ReLU(C_k(X_{k-1})))`` for k = 1..N (3x3 convs).
    * DMap: a 1x1 conv over the concatenated stack plus the residual ``X_N``; with height attention, scaled by
      ``1 + sigmoid(conv1x1(geometric features))`` (a gate that can only strengthen, never erase, the DMap).
    * Algorithm 1: class by the weight module, box and direction by deformable convolution driven by
      ``D_box``, IoU by the additive average ``(D_iou + P_iou) / 2``.

    Readings where the paper is ambiguous:

    * ``sigma(sqrt(P_cls * D_cls))`` multiplies logits that can be negative. We read it as the geometric mean of
      the two probabilities, ``sqrt(sigma(P_cls) * sigma(D_cls))``, computed as
      ``exp((logsigmoid(P) + logsigmoid(D)) / 2)``: always in (0, 1), finite gradients, exportable
      (:func:`~.layers.log_sigmoid`, exact in float32 where the exported ``Log(Sigmoid)`` is not).
    * Algorithm 1 computes ``D_dir`` but deforms the direction with ``D_box``; we follow the algorithm and do
      not build the unused ``FC_dir``.
    * The deformable convolutions start as the identity (centre tap) and the offsets as small random values, so
      training starts from the plain prediction line.

    Args:
        x (Tensor[B, C, H, W]): refined features. geometric (Tensor[B, C_g, H, W] | None): for height attention.
        defer_deformable (bool): leave the two deformable convolutions to be sampled where decoding reads them
            (``HeadMaps.deferred``, batch 1); the detector's ``predict`` does.
    """

    def __init__(self, config: TADHConfig, in_channels: int, num_anchors: int, num_classes: int,
                 num_dir_bins: int, geometric_channels: int | None):
        super().__init__()
        width = config.stack_channels
        self.conv_cls = nn.Conv2d(in_channels, num_anchors * num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, num_anchors * 7, 1)
        self.conv_dir_cls = nn.Conv2d(in_channels, num_anchors * num_dir_bins, 1)
        self.conv_iou = nn.Conv2d(in_channels, num_anchors, 1)
        self.perception_stack = nn.ModuleList(
            nn.Sequential(nn.Conv2d(in_channels if k == 0 else width, width, 3, padding=1, bias=False), nn.ReLU(),
                          nn.BatchNorm2d(width, eps=1e-3, momentum=0.01))
            for k in range(config.stack_depth))
        self.dmap = nn.Conv2d(config.stack_depth * width, width, 1)
        if config.height_attention:
            if geometric_channels is None:
                raise ValueError("height attention needs geometric-branch features; this neck provides none")
            self.height_attention = nn.Conv2d(geometric_channels, width, 1)
        else:
            self.height_attention = None
        self.fc_cls = nn.Conv2d(width, num_anchors * num_classes, 1)
        self.fc_box = nn.Conv2d(width, 2 * 3 * 3, 1)  # (dy, dx) offsets of the 3x3 deformable taps
        self.fc_iou = nn.Conv2d(width, num_anchors, 1)
        self.deform_box = DeformConv2d(num_anchors * 7, num_anchors * 7, 3, padding=1)
        self.deform_dir = DeformConv2d(num_anchors * num_dir_bins, num_anchors * num_dir_bins, 3, padding=1)
        self._init_weights()

    def _init_weights(self) -> None:
        prior_logit = -math.log((1 - _PRIOR) / _PRIOR)
        nn.init.constant_(self.conv_cls.bias, prior_logit)
        nn.init.constant_(self.fc_cls.bias, prior_logit)
        nn.init.normal_(self.conv_box.weight, std=0.001)
        nn.init.normal_(self.fc_box.weight, std=0.01)
        nn.init.zeros_(self.fc_box.bias)
        for deform in (self.deform_box, self.deform_dir):
            with torch.no_grad():
                deform.weight.zero_()
                channels = deform.weight.shape[0]
                deform.weight[torch.arange(channels), torch.arange(channels), 1, 1] = 1.0
                deform.bias.zero_()

    def forward(self, x: torch.Tensor, geometric: torch.Tensor | None = None, *,
                defer_deformable: bool = False) -> HeadMaps:
        p_cls, p_box, p_dir, p_iou = _float32(self.conv_cls(x), self.conv_box(x), self.conv_dir_cls(x),
                                              self.conv_iou(x))
        stack = []
        h = x
        for layer in self.perception_stack:
            h = layer(h)
            stack.append(h)
        dmap = self.dmap(torch.cat(stack, dim=1)) + stack[-1]
        if self.height_attention is not None:
            if geometric is None:
                raise ValueError("this TADH uses height attention: pass the geometric-branch features")
            dmap = dmap * (1 + torch.sigmoid(self.height_attention(geometric)))
        d_cls, d_box, d_iou = _float32(self.fc_cls(dmap), self.fc_box(dmap), self.fc_iou(dmap))
        cls_probs = torch.exp(0.5 * (log_sigmoid(p_cls) + log_sigmoid(d_cls)))
        iou = 0.5 * (d_iou + p_iou)
        deferred = DeferredDeformation(p_box, p_dir, d_box, self.deform_box, self.deform_dir)
        if defer_deformable:
            return HeadMaps(cls_probs, None, None, iou, deferred)
        return HeadMaps(cls_probs, *deferred.dense(), iou)
