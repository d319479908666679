"""``build_model``: a preset (or config) and an optional checkpoint to a ready :class:`SingleStageDetector`."""

from __future__ import annotations

from pathlib import Path

import torch

from .anchors import anchors_per_location, generate_anchors
from .center_head import CenterHead
from .config import CenterHeadConfig, DetectorConfig, PillarVFEConfig, SecondNeckConfig, TADHConfig, preset
from .detector import SingleStageDetector
from .heads import TADH, AnchorHeadSingle
from .pillars import PillarVFE, PointPillarScatter
from .base_bev_backbone import BaseBEVBackbone
from .sparse_backbone import VoxelBackBone8x
from .tadp_neck import TADPNeck
from .voxelizer import PillarVoxelizer, Voxelizer

__all__ = ["build_model", "load_checkpoint", "CheckpointError", "default_checkpoint", "describe_weights",
           "CHECKPOINTS_DIR"]

# The shipped weights: checkpoints/<preset>.safetensors in the working directory, else beside the package.
CHECKPOINTS_DIR = "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model: missing or unexpected keys, or shapes that differ."""


def build_model(config: str | DetectorConfig, checkpoint: str | Path | None = None,
                seed: int = 0) -> SingleStageDetector:
    """Build a detector from a preset name (``tadp_kitti_car``, ``second_kitti_car``, ``second_tadh_kitti_car``,
    ``tiny``) or a :class:`DetectorConfig`. Without a checkpoint the weights are a fixed-seed initialisation.
    Returned in eval mode."""
    if isinstance(config, str):
        config = preset(config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vfe = map_to_bev = None
        if isinstance(config.backbone, PillarVFEConfig):
            pillars = config.backbone
            voxelizer = PillarVoxelizer(config.voxel, config.point_features, pillars.use_absolute_xyz,
                                        pillars.with_distance)
            vfe = PillarVFE(pillars, voxelizer.out_features)
            map_to_bev = PointPillarScatter(vfe.out_channels)
            backbone_3d, bev_channels = None, vfe.out_channels
        else:
            voxelizer = Voxelizer(config.voxel, config.point_features)
            backbone_3d = VoxelBackBone8x(config.backbone, config.point_features, config.voxel.grid_size)
            bev_channels = backbone_3d.bev_channels
        if isinstance(config.neck, SecondNeckConfig):
            neck = BaseBEVBackbone(config.neck, bev_channels)
            geometric_channels = None
        else:
            neck = TADPNeck(config.neck, bev_channels)
            geometric_channels = neck.geometric_channels
        num_anchors = anchors_per_location(config.anchors)
        num_classes = len(config.class_names)
        bins = config.post.num_dir_bins
        if isinstance(config.head, CenterHeadConfig):
            head = CenterHead(config.head, neck.out_channels)
            anchors = torch.zeros(0, 7)
        else:
            if isinstance(config.head, TADHConfig):
                head = TADH(config.head, neck.out_channels, num_anchors, num_classes, bins, geometric_channels)
            else:
                head = AnchorHeadSingle(neck.out_channels, num_anchors, num_classes, bins)
            anchors = generate_anchors(config.anchors, config.voxel.point_range, config.bev_shape)
        model = SingleStageDetector(config, voxelizer, backbone_3d, neck, head, anchors, vfe=vfe,
                                    map_to_bev=map_to_bev)
    if checkpoint is not None:
        load_checkpoint(model, checkpoint)
    return model.eval()


def default_checkpoint(preset_name: str) -> Path | None:
    """The shipped checkpoint of a preset, or None: ``checkpoints/<preset>.safetensors`` in the working directory,
    else in the project checkout this package is installed from. Every command uses this one default (export,
    the torch backend of detect, parity, bench)."""
    for root in (Path.cwd(), Path(__file__).resolve().parents[1]):
        path = root / CHECKPOINTS_DIR / f"{preset_name}.safetensors"
        if path.exists():
            return path
    return None


def describe_weights(checkpoint: str | Path | None, seed: int = 0) -> str:
    """Which weights a model has, as the ONNX metadata and ``tadp detect``'s JSON say it."""
    if checkpoint is not None:
        return f"trained checkpoint {Path(checkpoint).name}"
    return f"fixed-seed initialisation (seed {seed}); NOT TRAINED"


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a checkpoint: ``.safetensors``, or a torch file read with ``weights_only=True`` (no code runs);
    OpenPCDet's ``{"model_state": ...}`` wrapper is unwrapped."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    data = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(data, dict) and "model_state" in data:
        data = data["model_state"]
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a state dict, found {type(data).__name__}")
    return data


def load_checkpoint(model: SingleStageDetector, checkpoint: str | Path | dict[str, torch.Tensor]) -> None:
    """Load weights strictly; raises :class:`CheckpointError` naming what does not fit.

    Keys follow OpenPCDet (``backbone_3d.*``, ``backbone_2d.*``, ``dense_head.*``); spconv 1.x weight layouts
    are transposed on load; OpenPCDet's ``global_step`` entry is ignored."""
    state = read_state_dict(checkpoint) if not isinstance(checkpoint, dict) else dict(checkpoint)
    state.pop("global_step", None)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"checkpoint does not fit {model.config.name}: missing {missing[:8]}"
                              f"{' ...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}"
                              f"{' ...' if len(unexpected) > 8 else ''}")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:  # shape mismatches
        raise CheckpointError(f"checkpoint does not fit {model.config.name}: {error}") from None
