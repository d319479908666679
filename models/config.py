"""Detector configuration: plain dataclasses, and the presets as functions that fill them in.

Coordinates are in the LiDAR frame (x forward, y left, z up); ranges and sizes are given in (x, y, z) order,
grids in (x, y, z) cells unless a docstring says ``(D, H, W)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

__all__ = [
    "VoxelConfig", "SparseBackboneConfig", "PillarVFEConfig", "SecondNeckConfig", "TFRANeckConfig", "AnchorHeadConfig",
    "TADHConfig", "CenterHeadConfig", "AnchorConfig", "PostProcessConfig", "DetectorConfig", "PRESETS", "preset",
]


@dataclass(frozen=True)
class VoxelConfig:
    """Voxel grid: ``point_range`` (x_min, y_min, z_min, x_max, y_max, z_max) in metres, ``voxel_size`` (x, y, z)."""

    point_range: tuple[float, ...] = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    voxel_size: tuple[float, float, float] = (0.05, 0.05, 0.1)
    max_points_per_voxel: int = 5
    max_voxels_train: int = 16000
    max_voxels_infer: int = 40000

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Cells along (x, y, z); 1408 x 1600 x 40 for the KITTI car defaults."""
        return tuple(int(round((self.point_range[i + 3] - self.point_range[i]) / self.voxel_size[i]))
                     for i in range(3))  # type: ignore[return-value]


@dataclass(frozen=True)
class SparseBackboneConfig:
    """SECOND's VoxelBackBone8x: widths of conv_input/conv1, conv2, conv3, conv4, and of conv_out."""

    channels: tuple[int, int, int, int] = (16, 32, 64, 64)
    out_channels: int = 128
    residual: bool = False  # VoxelResBackBone8x: two SparseBasicBlocks per stage instead of plain blocks


@dataclass(frozen=True)
class PillarVFEConfig:
    """PointPillars' pillar feature net (OpenPCDet ``PillarVFE``) in place of a sparse 3-D backbone: each pillar's
    points decorated with their offsets from the pillar's mean and centre (and, with ``use_absolute_xyz``, their
    own coordinates; with ``with_distance``, their range), then linear -> BatchNorm -> ReLU layers and a max over
    the pillar's point slots. The BEV map is the pillars scattered to the grid (``PointPillarScatter``)."""

    num_filters: tuple[int, ...] = (64,)
    use_norm: bool = True
    with_distance: bool = False
    use_absolute_xyz: bool = True


@dataclass(frozen=True)
class SecondNeckConfig:
    """SECOND's BEV backbone (OpenPCDet ``BaseBEVBackbone``)."""

    layer_nums: tuple[int, ...] = (5, 5)
    layer_strides: tuple[int, ...] = (1, 2)
    num_filters: tuple[int, ...] = (128, 256)
    upsample_strides: tuple[int, ...] = (1, 2)
    num_upsample_filters: tuple[int, ...] = (256, 256)


@dataclass(frozen=True)
class TFRANeckConfig:
    """TFRA + MSFA: branch widths at strides 1, 2, 4 of the BEV map (geometric, structural, semantic), the
    width every branch is unified to, the SC-Layer kernels and the SCConv pooling rate."""

    branch_channels: tuple[int, int, int] = (64, 128, 256)
    unified_channels: int = 128
    kernels: tuple[int, int] = (3, 5)
    pooling_rate: int = 4


@dataclass(frozen=True)
class AnchorHeadConfig:
    """SECOND's head (OpenPCDet ``AnchorHeadSingle``): 1x1 convs for class, box and direction bins."""


@dataclass(frozen=True)
class TADHConfig:
    """Task-aware deformable head: P-Stack depth N and width, and whether height attention is used."""

    stack_depth: int = 4
    stack_channels: int = 64
    height_attention: bool = True


@dataclass(frozen=True)
class CenterHeadConfig:
    """CenterPoint's head (OpenPCDet ``CenterHead``): one heatmap-and-regression head per class group.

    ``head_dict``: the regression branches ``(name, out_channels, num_conv)`` in OpenPCDet's ``HEAD_DICT`` order;
    ``head_order``: the order they are concatenated in (``center``, ``center_z``, ``dim``, ``rot``, and ``vel``
    where the boxes carry a velocity). Decoding keeps the ``max_obj_per_sample`` best peaks per group whose score is
    above the post-processing threshold and whose centre lies in ``post_center_limit_range``."""

    class_names_each_head: tuple[tuple[str, ...], ...] = (("Car",),)
    shared_conv_channel: int = 64
    use_bias_before_norm: bool = True
    num_hm_conv: int = 2
    head_dict: tuple[tuple[str, int, int], ...] = (("center", 2, 2), ("center_z", 1, 2), ("dim", 3, 2),
                                                   ("rot", 2, 2))
    head_order: tuple[str, ...] = ("center", "center_z", "dim", "rot")
    max_obj_per_sample: int = 500
    post_center_limit_range: tuple[float, ...] = (-75.2, -75.2, -2.0, 75.2, 75.2, 4.0)

    @property
    def box_size(self) -> int:
        """7 (x, y, z, l, w, h, yaw), or 9 with the velocity (vx, vy)."""
        return 9 if "vel" in self.head_order else 7


@dataclass(frozen=True)
class AnchorConfig:
    """Anchors of one class. ``bottom_height`` is the anchor's bottom z, as OpenPCDet's
    ``anchor_bottom_heights``: the centre is ``bottom_height + size[2] / 2`` (-1.78 + 0.78 = -1.0 for cars)."""

    class_name: str = "Car"
    size: tuple[float, float, float] = (3.9, 1.6, 1.56)  # l, w, h
    rotations: tuple[float, ...] = (0.0, math.pi / 2)
    bottom_height: float = -1.78
    matched_threshold: float = 0.6
    unmatched_threshold: float = 0.45


@dataclass(frozen=True)
class PostProcessConfig:
    """Decoding and the defaults the runtime applies after the graph.

    ``score_threshold`` and ``pre_nms_top_k`` act inside the model (``predict``), on the final score (the class
    probability, IoU-rectified as in CIA-SSD when the head predicts IoU: ``p * ((iou + 1) / 2) ** iou_power``).
    ``nms_iou`` and ``max_detections`` are the runtime's rotated-NMS defaults."""

    score_threshold: float = 0.1
    pre_nms_top_k: int = 1000
    nms_iou: float = 0.01
    max_detections: int = 100
    iou_power: float = 4.0
    dir_offset: float = 0.78539
    dir_limit_offset: float = 0.0
    num_dir_bins: int = 2


@dataclass(frozen=True)
class DetectorConfig:
    """A whole detector. ``point_columns``: the columns of an input point, x, y, z first (KITTI: x, y, z,
    reflectance; OpenPCDet's nuScenes configs add a timestamp, its Waymo configs an elongation); ``feature_map_stride``: the head's map against the voxel grid (8 for
    SECOND-style backbones, 2 for PointPillars), as OpenPCDet's ``feature_map_stride``."""

    name: str
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    backbone: SparseBackboneConfig | PillarVFEConfig = field(default_factory=SparseBackboneConfig)
    neck: SecondNeckConfig | TFRANeckConfig = field(default_factory=TFRANeckConfig)
    head: AnchorHeadConfig | TADHConfig | CenterHeadConfig = field(default_factory=TADHConfig)
    anchors: tuple[AnchorConfig, ...] = (AnchorConfig(),)
    post: PostProcessConfig = field(default_factory=PostProcessConfig)
    point_columns: tuple[str, ...] = ("x", "y", "z", "reflectance")
    feature_map_stride: int = 8

    @property
    def point_features(self) -> int:
        return len(self.point_columns)

    @property
    def class_names(self) -> tuple[str, ...]:
        if isinstance(self.head, CenterHeadConfig):
            return tuple(name for group in self.head.class_names_each_head for name in group)
        return tuple(a.class_name for a in self.anchors)

    @property
    def box_size(self) -> int:
        return self.head.box_size if isinstance(self.head, CenterHeadConfig) else 7

    @property
    def nms_groups(self) -> tuple[tuple[int, ...], ...] | None:
        """Labels suppressed together (CenterPoint: within each head's class group), or None: all together."""
        if not isinstance(self.head, CenterHeadConfig):
            return None
        groups, start = [], 0
        for names in self.head.class_names_each_head:
            groups.append(tuple(range(start, start + len(names))))
            start += len(names)
        return tuple(groups)

    @property
    def bev_shape(self) -> tuple[int, int]:
        """(H, W) of the head's maps (and of the anchor grid): the grid's (y, x) divided by
        ``feature_map_stride``."""
        gx, gy, _ = self.voxel.grid_size
        return gy // self.feature_map_stride, gx // self.feature_map_stride

    def to_dict(self) -> dict:
        data = asdict(self)
        data["backbone"]["kind"] = type(self.backbone).__name__
        data["neck"]["kind"] = type(self.neck).__name__
        data["head"]["kind"] = type(self.head).__name__
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> "DetectorConfig":
        data = dict(data)
        backbone, neck, head = dict(data["backbone"]), dict(data["neck"]), dict(data["head"])
        backbone_type = {"SparseBackboneConfig": SparseBackboneConfig, "PillarVFEConfig": PillarVFEConfig}[
            backbone.pop("kind", "SparseBackboneConfig")]
        neck_type = {"SecondNeckConfig": SecondNeckConfig, "TFRANeckConfig": TFRANeckConfig}[neck.pop("kind")]
        head_type = {"AnchorHeadConfig": AnchorHeadConfig, "TADHConfig": TADHConfig,
                     "CenterHeadConfig": CenterHeadConfig}[head.pop("kind")]
        return cls(
            name=data["name"],
            voxel=VoxelConfig(**_tuples(data["voxel"])),
            backbone=backbone_type(**_tuples(backbone)),
            neck=neck_type(**_tuples(neck)),
            head=head_type(**_tuples(head)),
            anchors=tuple(AnchorConfig(**_tuples(a)) for a in data["anchors"]),
            post=PostProcessConfig(**data["post"]),
            point_columns=tuple(data.get("point_columns", ("x", "y", "z", "reflectance"))),
            feature_map_stride=int(data.get("feature_map_stride", 8)),
        )


def _tuples(d: dict) -> dict:
    return {k: _tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _tuple(v):
    return tuple(_tuple(x) if isinstance(x, list) else x for x in v)


def tadp_kitti_car() -> DetectorConfig:
    """The paper's model: SP blocks, TFRA + MSFA, TADH with height attention; KITTI cars."""
    return DetectorConfig(name="tadp_kitti_car")


def second_kitti_car() -> DetectorConfig:
    """SECOND as OpenPCDet configures it, cars only: loads OpenPCDet SECOND checkpoints (car head).

    Anchor yaws are OpenPCDet's (0 and 1.57, not exactly pi / 2) so its checkpoints decode identically."""
    return DetectorConfig(name="second_kitti_car", neck=SecondNeckConfig(), head=AnchorHeadConfig(),
                          anchors=(AnchorConfig(rotations=(0.0, 1.57)),))


def second_tadh_kitti_car() -> DetectorConfig:
    """SECOND with TADH plugged in (the paper's Table 3); no geometric branch, so no height attention."""
    return DetectorConfig(name="second_tadh_kitti_car", neck=SecondNeckConfig(),
                          head=TADHConfig(height_attention=False))


def tadp_lite_kitti_car() -> DetectorConfig:
    """TADP at reduced size, the shipped trained model: 0.1 m voxels in x and y (704 x 800 x 40, BEV 88 x 100)
    and about a quarter of the widths, so that it trains on two CPU cores in about an hour. Same architecture,
    range and anchors as ``tadp_kitti_car``."""
    return DetectorConfig(
        name="tadp_lite_kitti_car",
        voxel=VoxelConfig(voxel_size=(0.1, 0.1, 0.1)),
        backbone=SparseBackboneConfig(channels=(8, 16, 32, 32), out_channels=64),
        neck=TFRANeckConfig(branch_channels=(32, 64, 128), unified_channels=64),
        head=TADHConfig(stack_channels=32),
    )


def tiny() -> DetectorConfig:
    """The TADP architecture at small widths and range, for fast tests: a 256 x 256 x 40 grid."""
    return DetectorConfig(
        name="tiny",
        voxel=VoxelConfig(point_range=(0.0, -25.6, -3.0, 51.2, 25.6, 1.0), voxel_size=(0.2, 0.2, 0.1),
                          max_voxels_train=8000, max_voxels_infer=16000),
        backbone=SparseBackboneConfig(channels=(8, 16, 16, 16), out_channels=16),
        neck=TFRANeckConfig(branch_channels=(16, 16, 32), unified_channels=16),
        head=TADHConfig(stack_channels=16),
    )


PRESETS = {f.__name__: f for f in (tadp_kitti_car, tadp_lite_kitti_car, second_kitti_car, second_tadh_kitti_car,
                                   tiny)}


def preset(name: str) -> DetectorConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
