"""The paper's losses (CIA-SSD's setup): focal class loss, smooth-L1 box loss with the sine difference for yaw,
cross-entropy direction loss, smooth-L1 IoU loss; weighted lambda 1, mu 1, omega 2, delta 0.2."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["LossWeights", "focal_loss", "smooth_l1", "sine_difference", "iou_loss"]


@dataclass(frozen=True)
class LossWeights:
    cls: float = 1.0  # lambda
    iou: float = 1.0  # mu
    box: float = 2.0  # omega
    dir: float = 0.2  # delta


def focal_loss(probs: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, alpha: float = 0.25,
               gamma: float = 2.0) -> torch.Tensor:
    """Sigmoid focal loss on probabilities ``[..., C]`` against one-hot ``targets``; ``weights [...]`` zero out
    ignored anchors. Summed (normalise by the positive count outside)."""
    p = probs.clamp(1e-6, 1 - 1e-6)
    positive = -alpha * (1 - p) ** gamma * torch.log(p)
    negative = -(1 - alpha) * p ** gamma * torch.log1p(-p)
    loss = torch.where(targets > 0, positive, negative)
    return (loss.sum(dim=-1) * weights).sum()


def smooth_l1(x: torch.Tensor, beta: float = 1.0 / 9.0) -> torch.Tensor:
    absolute = x.abs()
    return torch.where(absolute < beta, 0.5 * absolute ** 2 / beta, absolute - 0.5 * beta)


def sine_difference(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace the yaw residual pair by ``sin(p) cos(t)`` and ``cos(p) sin(t)``: their difference is
    ``sin(p - t)``, blind to the half-turn the direction classifier resolves (SECOND)."""
    p, t = pred[..., 6:7], target[..., 6:7]
    return (torch.cat([pred[..., :6], torch.sin(p) * torch.cos(t)], dim=-1),
            torch.cat([target[..., :6], torch.cos(p) * torch.sin(t)], dim=-1))


def iou_loss(pred: torch.Tensor, target_iou: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 between the IoU branch (``2 * IoU - 1`` scale) and the IoU of the decoded box with its
    ground truth, summed."""
    return smooth_l1(pred - (2 * target_iou - 1)).sum()
