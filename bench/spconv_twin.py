"""The same VoxelBackBone8x built from real spconv modules with our weights, timed against ours (both on one
thread: spconv's CPU kernels give wrong features with more)."""

from __future__ import annotations

from tadp.core.timing import median_ms

__all__ = ["spconv_backbone", "backbone_vs_spconv"]


def spconv_backbone(ours):
    """The same VoxelBackBone8x built from real spconv modules, with our weights (the keys are identical)."""
    import spconv.pytorch as spconv
    from torch import nn

    def convert(module):
        from tadp.models.ops import sparse as ours_sp

        if isinstance(module, ours_sp.SparseSequential):
            return spconv.SparseSequential(*[convert(m) for m in module._modules.values()])
        for ours_cls, ref_cls in ((ours_sp.SubMConv3d, spconv.SubMConv3d), (ours_sp.SparseConv3d, spconv.SparseConv3d)):
            if type(module) is ours_cls:
                g = module.geometry
                return ref_cls(module.in_channels, module.out_channels, g.kernel_size, stride=g.stride,
                               padding=g.padding, dilation=g.dilation, bias=module.bias is not None,
                               indice_key=module.indice_key)
        return module

    class Backbone(nn.Module):
        def __init__(self):
            super().__init__()
            for name in ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out"):
                setattr(self, name, convert(getattr(ours, name)))

        def forward(self, x):
            for name in ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out"):
                x = getattr(self, name)(x)
            return x

    ref = Backbone()
    ref.load_state_dict(ours.state_dict())
    return ref.eval(), spconv


def backbone_vs_spconv(model, features, indices, repeat):
    import torch

    from tadp.models.ops import sparse as ours_sp

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        try:
            ref, spconv = spconv_backbone(model.backbone_3d)
        except ImportError:
            return float("nan"), float("nan")
        shape = model.backbone_3d.sparse_shape
        with torch.no_grad():
            t_ref = median_ms(lambda: ref(spconv.SparseConvTensor(features, indices, shape, 1)), repeat)
            t_ours = median_ms(lambda: model.backbone_3d(ours_sp.SparseConvTensor(features, indices, shape, 1)),
                                repeat)
        return t_ref, t_ours
    finally:
        torch.set_num_threads(previous)
