"""Detection heads. Both return :class:`HeadMaps`: per-anchor maps in ``[B, A * k, H, W]`` layout."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .config import TADHConfig
from .layers import log_sigmoid
from .ops.deform_conv import DeformConv2d

__all__ = ["HeadMaps", "AnchorHeadSingle", "TADH"]

_PRIOR = 0.01  # initial foreground probability (focal-loss prior, as OpenPCDet and RetinaNet)


@dataclass
class HeadMaps:
    """Raw head outputs, anchor-major channels (channel ``a * k + j`` is value ``j`` of anchor ``a``).

    Attributes:
        cls_probs (Tensor[B, A * C, H, W]): class probabilities in [0, 1].
        box (Tensor[B, A * 7, H, W]): box residuals against the anchors.
        dir (Tensor[B, A * bins, H, W]): direction-bin logits.
        iou (Tensor[B, A, H, W] | None): predicted IoU in [-1, 1] scale (``2 * IoU - 1``), or None.
    """

    cls_probs: torch.Tensor
    box: torch.Tensor
    dir: torch.Tensor
    iou: torch.Tensor | None = None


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

    def forward(self, x: torch.Tensor, geometric: torch.Tensor | None = None) -> HeadMaps:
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
        box, direction = _float32(self.deform_box(p_box, d_box), self.deform_dir(p_dir, d_box))
        iou = 0.5 * (d_iou + p_iou)
        return HeadMaps(cls_probs, box, direction, iou)
