"""State dicts laid out exactly as OpenPCDet's models for its configs: every key and shape written out here from
OpenPCDet's module definitions (``pcdet/models``: VoxelBackBone8x, PillarVFE, BaseBEVBackbone, AnchorHeadSingle),
not read from our modules, so a renamed or reshaped parameter of ours fails to load.

Values are random at scales that keep activations in a useful range, with BatchNorm statistics that differ from
the identity, so parity compares non-trivial numbers and the heads give boxes above the score threshold."""

from __future__ import annotations

import torch

__all__ = ["second_state_dict", "pointpillar_state_dict", "centerpoint_state_dict", "save_openpcdet_checkpoint"]


class _Layout:
    def __init__(self, seed: int):
        self.gen = torch.Generator().manual_seed(seed)
        self.state: dict[str, torch.Tensor] = {}

    def bn(self, prefix: str, c: int) -> None:
        self.state[prefix + ".weight"] = torch.rand(c, generator=self.gen) + 0.5
        self.state[prefix + ".bias"] = torch.randn(c, generator=self.gen) * 0.1
        self.state[prefix + ".running_mean"] = torch.randn(c, generator=self.gen) * 0.1
        self.state[prefix + ".running_var"] = torch.rand(c, generator=self.gen) + 0.5
        self.state[prefix + ".num_batches_tracked"] = torch.tensor(1000)

    def w(self, key: str, *shape: int, fan_in: int | None = None) -> None:
        """He-scaled normal weights (``fan_in`` defaults to the product of the non-output dimensions)."""
        fan = fan_in if fan_in is not None else int(torch.tensor(shape[1:]).prod())
        self.state[key] = torch.randn(*shape, generator=self.gen) * (2.0 / fan) ** 0.5

    def b(self, key: str, c: int, mean: float = 0.0) -> None:
        self.state[key] = torch.randn(c, generator=self.gen) * 0.1 + mean


def _voxel_res_backbone_8x(layout: _Layout, in_channels: int) -> None:
    """OpenPCDet ``VoxelResBackBone8x``: conv_input, then per stage a strided post_act_block (not in conv1) and two
    ``SparseBasicBlock`` s (``conv1`` / ``conv2`` submanifold with bias, ``bn1`` / ``bn2``); widths 16, 32, 64, 128."""
    layout.w("backbone_3d.conv_input.0.weight", 16, 3, 3, 3, in_channels)
    layout.bn("backbone_3d.conv_input.1", 16)
    widths = {1: 16, 2: 32, 3: 64, 4: 128}
    for stage, width in widths.items():
        first = 0
        if stage > 1:
            layout.w(f"backbone_3d.conv{stage}.0.0.weight", width, 3, 3, 3, widths[stage - 1])
            layout.bn(f"backbone_3d.conv{stage}.0.1", width)
            first = 1
        for i in (first, first + 1):
            for conv in (1, 2):
                prefix = f"backbone_3d.conv{stage}.{i}"
                layout.state[f"{prefix}.conv{conv}.weight"] = torch.randn(
                    width, 3, 3, 3, width, generator=layout.gen) * (0.5 / (27 * width)) ** 0.5
                layout.b(f"{prefix}.conv{conv}.bias", width)
                layout.bn(f"{prefix}.bn{conv}", width)
    layout.w("backbone_3d.conv_out.0.weight", 128, 3, 1, 1, 128)
    layout.bn("backbone_3d.conv_out.1", 128)


def _center_head(layout: _Layout, in_channels: int, groups: list[int], with_velocity: bool, hm_bias: float) -> None:
    """OpenPCDet ``CenterHead``: ``shared_conv`` (Conv3x3 with bias, USE_BIAS_BEFORE_NORM, BatchNorm2d, ReLU), then
    per class group a ``SeparateHead``: each branch (``center`` 2, ``center_z`` 1, ``dim`` 3, ``rot`` 2, ``vel`` 2,
    ``hm`` one per class) is ``0`` = (Conv3x3 with bias, BatchNorm2d, ReLU) and ``1`` = Conv3x3 with bias."""
    layout.w("dense_head.shared_conv.0.weight", 64, in_channels, 3, 3)
    layout.b("dense_head.shared_conv.0.bias", 64)
    layout.bn("dense_head.shared_conv.1", 64)
    branches = {"center": (2, 0.0), "center_z": (1, -1.0), "dim": (3, 0.5), "rot": (2, 0.7)}
    if with_velocity:
        branches["vel"] = (2, 0.0)
    for h, classes in enumerate(groups):
        for name, (out, bias) in {**branches, "hm": (classes, hm_bias)}.items():
            prefix = f"dense_head.heads_list.{h}.{name}"
            layout.w(f"{prefix}.0.0.weight", 64, 64, 3, 3)
            layout.b(f"{prefix}.0.0.bias", 64)
            layout.bn(f"{prefix}.0.1", 64)
            scale = 1.5 if name == "hm" else 0.3
            layout.state[f"{prefix}.1.weight"] = torch.randn(out, 64, 3, 3, generator=layout.gen) * scale / 24.0
            layout.b(f"{prefix}.1.bias", out, bias)


def _voxel_backbone_8x(layout: _Layout, in_channels: int) -> None:
    """OpenPCDet ``VoxelBackBone8x``: spconv 2.x weights ``[Cout, kz, ky, kx, Cin]``, post_act_block = conv, BN,
    ReLU (children 0 and 1)."""
    layout.w("backbone_3d.conv_input.0.weight", 16, 3, 3, 3, in_channels)
    layout.bn("backbone_3d.conv_input.1", 16)
    layout.w("backbone_3d.conv1.0.0.weight", 16, 3, 3, 3, 16)
    layout.bn("backbone_3d.conv1.0.1", 16)
    for stage, (cin, cout) in {2: (16, 32), 3: (32, 64), 4: (64, 64)}.items():
        for i in range(3):
            layout.w(f"backbone_3d.conv{stage}.{i}.0.weight", cout, 3, 3, 3, cin if i == 0 else cout)
            layout.bn(f"backbone_3d.conv{stage}.{i}.1", cout)
    layout.w("backbone_3d.conv_out.0.weight", 128, 3, 1, 1, 64)
    layout.bn("backbone_3d.conv_out.1", 128)


def _base_bev_backbone(layout: _Layout, in_channels: int, layer_nums, filters, strides_up, filters_up) -> None:
    """OpenPCDet ``BaseBEVBackbone``: ``blocks.i`` = ZeroPad2d, Conv(stride), BN, ReLU, then (Conv, BN, ReLU) x
    layer_num; ``deblocks.i`` = ConvTranspose2d (weight ``[Cin, Cout, k, k]``), BN, ReLU."""
    widths_in = [in_channels, *filters[:-1]]
    for level, (cin, cout, depth) in enumerate(zip(widths_in, filters, layer_nums)):
        layout.w(f"backbone_2d.blocks.{level}.1.weight", cout, cin, 3, 3)
        layout.bn(f"backbone_2d.blocks.{level}.2", cout)
        for k in range(depth):
            layout.w(f"backbone_2d.blocks.{level}.{4 + 3 * k}.weight", cout, cout, 3, 3)
            layout.bn(f"backbone_2d.blocks.{level}.{5 + 3 * k}", cout)
        up, up_width = strides_up[level], filters_up[level]
        layout.w(f"backbone_2d.deblocks.{level}.0.weight", cout, up_width, up, up, fan_in=cout)
        layout.bn(f"backbone_2d.deblocks.{level}.1", up_width)


def _anchor_head_single(layout: _Layout, in_channels: int, num_anchors: int, num_classes: int,
                        cls_bias: float, cls_scale: float = 1.0, box_scale: float = 0.3) -> None:
    """OpenPCDet ``AnchorHeadSingle``: 1x1 ``conv_cls`` (A * C), ``conv_box`` (A * 7), ``conv_dir_cls`` (A * 2)."""
    for name, out in (("conv_cls", num_anchors * num_classes), ("conv_box", num_anchors * 7),
                      ("conv_dir_cls", num_anchors * 2)):
        layout.state[f"dense_head.{name}.weight"] = torch.randn(out, in_channels, 1, 1, generator=layout.gen) * (
            1.0 / in_channels) ** 0.5 * {"conv_box": box_scale, "conv_cls": cls_scale}.get(name, 1.0)
        layout.b(f"dense_head.{name}.bias", out, cls_bias if name == "conv_cls" else 0.0)


def second_state_dict(num_classes: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """``cfgs/kitti_models/second.yaml``: MeanVFE (no parameters), VoxelBackBone8x on 4 point features,
    HeightCompression (256), BaseBEVBackbone [5, 5] / [128, 256] / up [1, 2] x [256, 256], AnchorHeadSingle with two
    rotations per class."""
    layout = _Layout(seed)
    _voxel_backbone_8x(layout, 4)
    _base_bev_backbone(layout, 256, (5, 5), (128, 256), (1, 2), (256, 256))
    _anchor_head_single(layout, 512, 2 * num_classes, num_classes, cls_bias=-4.0)
    return layout.state


def pointpillar_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """``cfgs/kitti_models/pointpillar.yaml``: PillarVFE with one PFNLayer (10 decorated features -> 64, linear
    without bias, BatchNorm1d ``norm``), PointPillarScatter (no parameters), BaseBEVBackbone [3, 5, 5] / [64, 128,
    256] / up [1, 2, 4] x [128, 128, 128], AnchorHeadSingle (3 classes, 6 anchors per location)."""
    layout = _Layout(seed)
    layout.w("vfe.pfn_layers.0.linear.weight", 64, 10)
    layout.bn("vfe.pfn_layers.0.norm", 64)
    _base_bev_backbone(layout, 64, (3, 5, 5), (64, 128, 256), (1, 2, 4), (128, 128, 128))
    _anchor_head_single(layout, 384, 6, 3, cls_bias=-5.8, cls_scale=0.2, box_scale=0.03)
    return layout.state


def centerpoint_state_dict(dataset: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """``nuscenes``: ``cbgs_voxel0075_res3d_centerpoint.yaml`` (VoxelResBackBone8x on 5 point features, six heads
    of 1, 2, 2, 1, 2, 2 classes with velocity); ``waymo``: ``centerpoint_without_resnet.yaml`` (VoxelBackBone8x on
    5 point features, one head of 3 classes, no velocity). Both: HeightCompression (256), BaseBEVBackbone
    [5, 5] / [128, 256] / up [1, 2] x [256, 256], CenterHead with SHARED_CONV_CHANNEL 64."""
    layout = _Layout(seed)
    if dataset == "nuscenes":
        _voxel_res_backbone_8x(layout, 5)
    else:
        _voxel_backbone_8x(layout, 5)
    _base_bev_backbone(layout, 256, (5, 5), (128, 256), (1, 2), (256, 256))
    if dataset == "nuscenes":
        _center_head(layout, 512, [1, 2, 2, 1, 2, 2], with_velocity=True, hm_bias=-5.5)
    else:
        _center_head(layout, 512, [3], with_velocity=False, hm_bias=-4.5)
    return layout.state


def save_openpcdet_checkpoint(state: dict[str, torch.Tensor], path) -> None:
    """As OpenPCDet's ``save_checkpoint`` writes it: ``model_state`` with the model's ``global_step`` buffer,
    beside the epoch, iteration and version."""
    torch.save({"model_state": {**state, "global_step": torch.tensor([1000])}, "epoch": 80, "it": 1000,
                "optimizer_state": None, "version": "pcdet+0.6.0"}, path)
