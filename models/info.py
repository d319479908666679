"""Model facts for ``tadp info``: parameters and FLOPs per stage, measured on a real cloud."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from tadp.core.stages import STAGES
from tadp.core.timing import stage_median_ms

from .detector import SingleStageDetector

__all__ = ["StageCost", "stage_costs", "sparse_pair_flops"]


@dataclass
class StageCost:
    name: str
    parameters: int
    flops: int  # multiply-adds counted as 2, as torch's FlopCounterMode
    milliseconds: float


def _count(fn, repeat: int = 3):
    """``fn()``'s result, its FLOPs, and its median time outside the counter (the counter's dispatch overhead
    would distort the time): over ``repeat`` runs, or more for a fast stage (:func:`stage_median_ms`)."""
    counter = FlopCounterMode(display=False)
    with counter:
        out = fn()
    return out, counter.get_total_flops(), stage_median_ms(fn, repeat)


def _params(model, names: tuple[str, ...]) -> int:
    modules = [getattr(model, name, None) for name in names]
    return sum(p.numel() for m in modules if m is not None for p in m.parameters())


@torch.no_grad()
def stage_costs(model: SingleStageDetector, points: torch.Tensor) -> list[StageCost]:
    """FLOPs and median time of each stage on ``points [N, 4]`` (one untimed warm-up pass first).

    The sparse backbone's FLOPs are those executed by the gather-GEMMs, missing neighbours (zero rows)
    included; :func:`sparse_pair_flops` gives the part spent on real neighbour pairs."""
    model.eval()
    model.predict(points)
    (features, coords), f_vox, t_vox = _count(lambda: model.voxelize(points))
    indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
    bev, f_bb, t_bb = _count(lambda: model.bev_map(features, indices, 1))
    (neck, geometric), f_neck, t_neck = _count(lambda: model.neck(bev))
    maps, f_head, t_head = _count(lambda: model.head(neck, geometric, defer_deformable=True))
    _, f_dec, t_dec = _count(lambda: model.decode(maps))
    measured = {"voxelize": (f_vox, t_vox), "sparse backbone": (f_bb, t_bb), "neck": (f_neck, t_neck),
                "head": (f_head, t_head), "decode": (f_dec, t_dec)}
    # Eager PyTorch builds the index maps inside the sparse backbone's modules: they are timed with it.
    return [StageCost(stage.name, _params(model, stage.modules), *measured[stage.name])
            for stage in STAGES if stage.name in measured]


@torch.no_grad()
def sparse_pair_flops(model: SingleStageDetector, points: torch.Tensor) -> int:
    """FLOPs of the sparse backbone counting only real (input, output, tap) pairs, as spconv executes them."""
    from .ops.sparse.conv import _SparseConv3d

    total = 0

    def hook(module, inputs, output):
        nonlocal total
        x = inputs[0]
        recorded = x.indice_dict.get(module.indice_key) if module.indice_key else None
        neighbors = recorded.neighbors if recorded is not None and recorded.out_indices is output.indices \
            else None
        if neighbors is None:
            return
        total += 2 * int((neighbors < x.features.shape[0]).sum()) * module.in_channels * module.out_channels

    if model.backbone_3d is None:  # PointPillars: no sparse convolutions
        return 0
    handles = [m.register_forward_hook(hook) for m in model.backbone_3d.modules() if isinstance(m, _SparseConv3d)]
    try:
        features, coords = model.voxelize(points)
        model.bev_map(features, torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1), 1)
    finally:
        for h in handles:
            h.remove()
    return total
