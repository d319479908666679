"""SECOND's residual box coder and direction-bin decoding (OpenPCDet ``ResidualCoder``, ``limit_period``)."""

from __future__ import annotations

import math

import torch

__all__ = ["SIZE_DELTA_CLAMP", "encode_boxes", "decode_boxes", "limit_period", "apply_direction"]

# Largest |log(size / anchor size)| decoded: sizes stay within 1/62.5 and 62.5 times the anchor's (detectron2's
# ``scale_clamp``, log(1000 / 16), made symmetric). Without it a background anchor's size delta of 40 decodes
# through ``exp`` to a 1e17 m box, and one of -8 to a 1 mm box: both are far outside any object, and both turn a
# float32 rounding difference into a large difference of the decoded box, so no runtime could match another's.
SIZE_DELTA_CLAMP = math.log(1000.0 / 16.0)


def encode_boxes(boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Residuals ``[..., 7]`` of ``boxes`` against ``anchors`` (both ``x, y, z, l, w, h, yaw``).

    ``x, y`` relative to the anchor's BEV diagonal, ``z`` to its height, sizes as log ratios, yaw as a plain
    difference (the loss takes its sine)."""
    xa, ya, za, la, wa, ha, ra = torch.unbind(anchors, dim=-1)
    xg, yg, zg, lg, wg, hg, rg = torch.unbind(boxes, dim=-1)
    la, wa, ha = la.clamp(min=1e-5), wa.clamp(min=1e-5), ha.clamp(min=1e-5)
    lg, wg, hg = lg.clamp(min=1e-5), wg.clamp(min=1e-5), hg.clamp(min=1e-5)
    diagonal = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([(xg - xa) / diagonal, (yg - ya) / diagonal, (zg - za) / ha,
                        torch.log(lg / la), torch.log(wg / wa), torch.log(hg / ha), rg - ra], dim=-1)


def decode_boxes(deltas: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`encode_boxes`: boxes ``[..., 7]`` from residuals ``[..., 7]`` and anchors.

    The size residuals are clamped to ``[-SIZE_DELTA_CLAMP, SIZE_DELTA_CLAMP]`` first, so a decoded size is within
    62.5 times the anchor's either way; residuals inside that range decode exactly as without the clamp."""
    xa, ya, za, la, wa, ha, ra = torch.unbind(anchors, dim=-1)
    xt, yt, zt, lt, wt, ht, rt = torch.unbind(deltas, dim=-1)
    lt, wt, ht = (t.clamp(-SIZE_DELTA_CLAMP, SIZE_DELTA_CLAMP) for t in (lt, wt, ht))
    diagonal = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([xt * diagonal + xa, yt * diagonal + ya, zt * ha + za,
                        torch.exp(lt) * la, torch.exp(wt) * wa, torch.exp(ht) * ha, rt + ra], dim=-1)


def limit_period(value: torch.Tensor, offset: float = 0.5, period: float = math.pi) -> torch.Tensor:
    """``value`` wrapped into ``[-offset * period, (1 - offset) * period)``."""
    return value - torch.floor(value / period + offset) * period


def apply_direction(yaw: torch.Tensor, direction_bin: torch.Tensor, num_bins: int, dir_offset: float,
                    dir_limit_offset: float) -> torch.Tensor:
    """Resolve the heading ambiguity of the regressed yaw with the direction classifier's bin, as OpenPCDet."""
    period = 2 * math.pi / num_bins
    wrapped = limit_period(yaw - dir_offset, dir_limit_offset, period)
    return wrapped + dir_offset + period * direction_bin.to(yaw.dtype)
