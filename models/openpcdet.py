"""A user's OpenPCDet model: its YAML config read as OpenPCDet reads it, turned into a :class:`DetectorConfig`
whose modules carry OpenPCDet's parameter names, so the checkpoint's ``model_state`` loads strictly.

    model = build_model_from_openpcdet("cfgs/kitti_models/second.yaml", "second_7862.pth")

Only what inference needs is read: ``CLASS_NAMES``; from ``DATA_CONFIG`` the ``POINT_CLOUD_RANGE``, the
``transform_points_to_voxels`` processor (``VOXEL_SIZE``, ``MAX_POINTS_PER_VOXEL``, ``MAX_NUMBER_OF_VOXELS``) and
``POINT_FEATURE_ENCODING``'s used features; ``MODEL`` (module names and their options) and its
``POST_PROCESSING``. A module or an option this project does not implement is an :class:`OpenPCDetConfigError`
that names it and lists what is supported; nothing is silently approximated.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from .config import (AnchorConfig, AnchorHeadConfig, CenterHeadConfig, DetectorConfig, PillarVFEConfig,
                     PostProcessConfig, SecondNeckConfig, SparseBackboneConfig, VoxelConfig)

__all__ = ["OpenPCDetConfigError", "SUPPORTED_MODULES", "read_openpcdet_yaml", "detector_config_from_openpcdet",
           "build_model_from_openpcdet", "openpcdet_source"]

# MODEL.<section>.NAME values that are implemented, per section.
SUPPORTED_MODULES: dict[str, tuple[str, ...]] = {
    "VFE": ("MeanVFE", "PillarVFE"),
    "BACKBONE_3D": ("VoxelBackBone8x", "VoxelResBackBone8x"),
    "MAP_TO_BEV": ("HeightCompression", "PointPillarScatter"),
    "BACKBONE_2D": ("BaseBEVBackbone",),
    "DENSE_HEAD": ("AnchorHeadSingle", "CenterHead"),
}


class OpenPCDetConfigError(ValueError):
    """An OpenPCDet config this project cannot build exactly: a missing entry, an unsupported module or option."""


def _merge(config: dict, new: dict, path: Path) -> dict:
    """OpenPCDet's ``merge_new_config``: ``_BASE_CONFIG_`` is loaded first, then every key overrides it; nested
    dicts merge key by key, lists and scalars replace."""
    if "_BASE_CONFIG_" in new:
        config.update(read_openpcdet_yaml(_find_base(new["_BASE_CONFIG_"], path)))
    for key, value in new.items():
        if key == "_BASE_CONFIG_":
            continue
        if isinstance(value, dict):
            config[key] = _merge(dict(config.get(key) or {}), value, path)
        else:
            config[key] = value
    return config


def _find_base(name: str, path: Path) -> Path:
    """``_BASE_CONFIG_`` is relative to OpenPCDet's ``tools/`` folder (``cfgs/dataset_configs/...``): looked up
    beside the config, in each folder above it, then in the working directory."""
    candidates = [folder / name for folder in [path.parent, *path.parent.parents]] + [Path.cwd() / name]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise OpenPCDetConfigError(f"{path}: _BASE_CONFIG_ {name!r} not found beside the config, in a folder above it, "
                               f"or in the working directory")


def read_openpcdet_yaml(path: str | Path) -> dict:
    """The merged config of an OpenPCDet YAML file, ``_BASE_CONFIG_`` includes resolved."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise OpenPCDetConfigError(f"cannot read {path}: {error.strerror or error}") from None
    except yaml.YAMLError as error:
        raise OpenPCDetConfigError(f"{path} is not valid YAML: {error}") from None
    if not isinstance(data, dict):
        raise OpenPCDetConfigError(f"{path}: expected a mapping at the top level, found {type(data).__name__}")
    return _merge({}, data, path)


def _get(section: dict, key: str, where: str, default: Any = ...) -> Any:
    if key in section and section[key] is not None:
        return section[key]
    if default is ...:
        raise OpenPCDetConfigError(f"{where}.{key} is missing")
    return default


def _module(model: dict, section: str) -> tuple[str | None, dict]:
    """``MODEL.<section>``'s NAME (None where the section is absent) and its options, checked as supported."""
    cfg = model.get(section)
    if cfg is None:
        return None, {}
    name = _get(cfg, "NAME", f"MODEL.{section}")
    if name not in SUPPORTED_MODULES[section]:
        supported = "; ".join(f"{s}: {', '.join(names)}" for s, names in SUPPORTED_MODULES.items())
        raise OpenPCDetConfigError(f"MODEL.{section}.NAME {name!r} is not supported. Supported modules: {supported}")
    return name, cfg


def _unsupported(where: str, value: Any, why: str) -> OpenPCDetConfigError:
    return OpenPCDetConfigError(f"{where} = {value!r} is not supported: {why}")


def _voxel_config(data: dict) -> VoxelConfig:
    point_range = tuple(float(v) for v in _get(data, "POINT_CLOUD_RANGE", "DATA_CONFIG"))
    processors = [p for p in _get(data, "DATA_PROCESSOR", "DATA_CONFIG")
                  if p.get("NAME") == "transform_points_to_voxels"]
    if not processors:
        raise OpenPCDetConfigError("DATA_CONFIG.DATA_PROCESSOR has no transform_points_to_voxels entry")
    voxels = processors[-1]
    where = "DATA_CONFIG.DATA_PROCESSOR.transform_points_to_voxels"
    caps = _get(voxels, "MAX_NUMBER_OF_VOXELS", where)
    if not isinstance(caps, dict):
        caps = {"train": caps, "test": caps}
    return VoxelConfig(point_range=point_range, voxel_size=tuple(float(v) for v in _get(voxels, "VOXEL_SIZE", where)),
                       max_points_per_voxel=int(_get(voxels, "MAX_POINTS_PER_VOXEL", where)),
                       max_voxels_train=int(caps["train"]), max_voxels_infer=int(caps["test"]))


def _point_columns(data: dict) -> tuple[str, ...]:
    encoding = _get(data, "POINT_FEATURE_ENCODING", "DATA_CONFIG")
    where = "DATA_CONFIG.POINT_FEATURE_ENCODING"
    kind = encoding.get("encoding_type", "absolute_coordinates_encoding")
    if kind != "absolute_coordinates_encoding":
        raise _unsupported(f"{where}.encoding_type", kind, "only absolute_coordinates_encoding is implemented")
    used = tuple(_get(encoding, "used_feature_list", where))
    source = tuple(encoding.get("src_feature_list", used))
    if used[:3] != ("x", "y", "z") or source[:len(used)] != used or not 4 <= len(used) <= 16:
        raise _unsupported(f"{where}.used_feature_list", list(used),
                           f"the graph reads the first columns of a point as they come: the used features must be "
                           f"x, y, z and 1 to 13 more, the first of src_feature_list {list(source)}")
    return used


def _backbone(model: dict) -> tuple[SparseBackboneConfig | PillarVFEConfig, int]:
    """The config of what turns voxels into the BEV map, and the BEV map's channel count."""
    vfe, vfe_cfg = _module(model, "VFE")
    backbone, backbone_cfg = _module(model, "BACKBONE_3D")
    to_bev, to_bev_cfg = _module(model, "MAP_TO_BEV")
    if vfe is None:
        raise OpenPCDetConfigError("MODEL.VFE is missing")
    if vfe == "PillarVFE":
        if backbone is not None or to_bev != "PointPillarScatter":
            raise OpenPCDetConfigError(f"PillarVFE is built with MAP_TO_BEV PointPillarScatter and no BACKBONE_3D; "
                                       f"found BACKBONE_3D {backbone}, MAP_TO_BEV {to_bev}")
        pillars = PillarVFEConfig(num_filters=tuple(int(v) for v in _get(vfe_cfg, "NUM_FILTERS", "MODEL.VFE")),
                                  use_norm=bool(_get(vfe_cfg, "USE_NORM", "MODEL.VFE", True)),
                                  with_distance=bool(_get(vfe_cfg, "WITH_DISTANCE", "MODEL.VFE", False)),
                                  use_absolute_xyz=bool(_get(vfe_cfg, "USE_ABSLOTE_XYZ", "MODEL.VFE", True)))
        bev = int(_get(to_bev_cfg, "NUM_BEV_FEATURES", "MODEL.MAP_TO_BEV"))
        if bev != pillars.num_filters[-1]:
            raise OpenPCDetConfigError(f"MODEL.MAP_TO_BEV.NUM_BEV_FEATURES {bev} differs from the pillar net's "
                                       f"output width {pillars.num_filters[-1]}")
        return pillars, bev
    if backbone is None or to_bev != "HeightCompression":
        raise OpenPCDetConfigError(f"MeanVFE is built with a BACKBONE_3D and MAP_TO_BEV HeightCompression; found "
                                   f"BACKBONE_3D {backbone}, MAP_TO_BEV {to_bev}")
    if backbone_cfg.get("last_pad", 0) != 0:
        raise _unsupported("MODEL.BACKBONE_3D.last_pad", backbone_cfg["last_pad"], "conv_out is built with padding 0")
    bev = int(_get(to_bev_cfg, "NUM_BEV_FEATURES", "MODEL.MAP_TO_BEV"))
    if backbone == "VoxelResBackBone8x":
        return SparseBackboneConfig(channels=(16, 32, 64, 128), out_channels=128, residual=True), bev
    return SparseBackboneConfig(), bev


def _neck(model: dict) -> SecondNeckConfig:
    _, cfg = _module(model, "BACKBONE_2D")
    if not cfg:
        raise OpenPCDetConfigError("MODEL.BACKBONE_2D is missing")
    where = "MODEL.BACKBONE_2D"
    layer_nums = tuple(int(v) for v in _get(cfg, "LAYER_NUMS", where))
    strides = tuple(int(v) for v in _get(cfg, "LAYER_STRIDES", where))
    filters = tuple(int(v) for v in _get(cfg, "NUM_FILTERS", where))
    up_strides = _get(cfg, "UPSAMPLE_STRIDES", where)
    up_filters = tuple(int(v) for v in _get(cfg, "NUM_UPSAMPLE_FILTERS", where))
    if not len(layer_nums) == len(strides) == len(filters) == len(up_strides) == len(up_filters):
        raise _unsupported(f"{where}.UPSAMPLE_STRIDES", up_strides,
                           "one upsampling per level is implemented (no extra final deblock)")
    if any(float(s) < 1 or float(s) != int(s) for s in up_strides):
        raise _unsupported(f"{where}.UPSAMPLE_STRIDES", up_strides, "strided (downsampling) deblocks are not built")
    return SecondNeckConfig(layer_nums=layer_nums, layer_strides=strides, num_filters=filters,
                            upsample_strides=tuple(int(s) for s in up_strides), num_upsample_filters=up_filters)


def _anchor_head(head: dict, class_names: tuple[str, ...]) -> tuple[tuple[AnchorConfig, ...], int, dict]:
    where = "MODEL.DENSE_HEAD"
    if head.get("CLASS_AGNOSTIC", False):
        raise _unsupported(f"{where}.CLASS_AGNOSTIC", True, "the head is built with one score per class")
    if not head.get("USE_DIRECTION_CLASSIFIER", False):
        raise _unsupported(f"{where}.USE_DIRECTION_CLASSIFIER", head.get("USE_DIRECTION_CLASSIFIER"),
                           "the decoding resolves the heading with the direction classifier")
    coder = head.get("TARGET_ASSIGNER_CONFIG", {}).get("BOX_CODER", "ResidualCoder")
    coder_cfg = head.get("TARGET_ASSIGNER_CONFIG", {}).get("BOX_CODER_CONFIG", {}) or {}
    if coder != "ResidualCoder" or coder_cfg.get("encode_angle_by_sincos", False) or coder_cfg.get("code_size", 7) != 7:
        raise _unsupported(f"{where}.TARGET_ASSIGNER_CONFIG.BOX_CODER", coder,
                           "OpenPCDet's ResidualCoder with 7 values is implemented")
    anchors, strides = [], set()
    for i, cfg in enumerate(_get(head, "ANCHOR_GENERATOR_CONFIG", where)):
        at = f"{where}.ANCHOR_GENERATOR_CONFIG[{i}]"
        sizes, heights = cfg["anchor_sizes"], cfg["anchor_bottom_heights"]
        if len(sizes) != 1 or len(heights) != 1:
            raise _unsupported(f"{at}.anchor_sizes / anchor_bottom_heights", [sizes, heights],
                               "one size and one bottom height per class are implemented")
        if cfg.get("align_center", False):
            raise _unsupported(f"{at}.align_center", True, "anchors are laid out with align_center False")
        strides.add(int(cfg["feature_map_stride"]))
        anchors.append(AnchorConfig(class_name=str(cfg["class_name"]),
                                    size=tuple(float(v) for v in sizes[0]),
                                    rotations=tuple(float(r) for r in cfg["anchor_rotations"]),
                                    bottom_height=float(heights[0]),
                                    matched_threshold=float(cfg.get("matched_threshold", 0.6)),
                                    unmatched_threshold=float(cfg.get("unmatched_threshold", 0.45))))
    if tuple(a.class_name for a in anchors) != class_names:
        raise OpenPCDetConfigError(f"{where}.ANCHOR_GENERATOR_CONFIG's classes {[a.class_name for a in anchors]} "
                                   f"must be CLASS_NAMES {list(class_names)}, in that order")
    if len(strides) != 1:
        raise _unsupported(f"{where}.ANCHOR_GENERATOR_CONFIG feature_map_stride", sorted(strides),
                           "one feature map serves every class")
    direction = {"dir_offset": float(head.get("DIR_OFFSET", 0.0)),
                 "dir_limit_offset": float(head.get("DIR_LIMIT_OFFSET", 0.0)),
                 "num_dir_bins": int(head.get("NUM_DIR_BINS", 2))}
    return tuple(anchors), strides.pop(), direction


def _post(model: dict, direction: dict) -> PostProcessConfig:
    post = _get(model, "POST_PROCESSING", "MODEL")
    nms = _get(post, "NMS_CONFIG", "MODEL.POST_PROCESSING")
    where = "MODEL.POST_PROCESSING.NMS_CONFIG"
    if nms.get("MULTI_CLASSES_NMS", False):
        raise _unsupported(f"{where}.MULTI_CLASSES_NMS", True, "the runtime's NMS is class-agnostic, as OpenPCDet's "
                           "default")
    if nms.get("NMS_TYPE", "nms_gpu") not in ("nms_gpu", "nms_normal"):
        raise _unsupported(f"{where}.NMS_TYPE", nms["NMS_TYPE"], "rotated BEV NMS (nms_gpu / nms_normal) is "
                           "implemented")
    return PostProcessConfig(score_threshold=float(_get(post, "SCORE_THRESH", "MODEL.POST_PROCESSING")),
                             pre_nms_top_k=int(_get(nms, "NMS_PRE_MAXSIZE", where)),
                             nms_iou=float(_get(nms, "NMS_THRESH", where)),
                             max_detections=int(_get(nms, "NMS_POST_MAXSIZE", where)), **direction)


_CENTER_BRANCHES = {"center": 2, "center_z": 1, "dim": 3, "rot": 2, "vel": 2}


def _center_head(head: dict, class_names: tuple[str, ...]) -> tuple[CenterHeadConfig, int, PostProcessConfig]:
    where = "MODEL.DENSE_HEAD"
    if head.get("CLASS_AGNOSTIC", False):
        raise _unsupported(f"{where}.CLASS_AGNOSTIC", True, "the head is built with one heatmap per class")
    groups = tuple(tuple(str(n) for n in names if n in class_names)
                   for names in _get(head, "CLASS_NAMES_EACH_HEAD", where))
    if sorted(n for g in groups for n in g) != sorted(class_names):
        raise OpenPCDetConfigError(f"{where}.CLASS_NAMES_EACH_HEAD {[list(g) for g in groups]} must hold each of "
                                   f"CLASS_NAMES {list(class_names)} once")
    separate = _get(head, "SEPARATE_HEAD_CFG", where)
    order = tuple(_get(separate, "HEAD_ORDER", f"{where}.SEPARATE_HEAD_CFG"))
    head_dict = _get(separate, "HEAD_DICT", f"{where}.SEPARATE_HEAD_CFG")
    expected = ("center", "center_z", "dim", "rot")
    if order not in (expected, expected + ("vel",)):
        raise _unsupported(f"{where}.SEPARATE_HEAD_CFG.HEAD_ORDER", list(order),
                           "center, center_z, dim, rot (and vel) are decoded, in that order")
    branches = []
    for name, spec in head_dict.items():
        if name not in order or int(spec["out_channels"]) != _CENTER_BRANCHES[name]:
            raise _unsupported(f"{where}.SEPARATE_HEAD_CFG.HEAD_DICT.{name}", dict(spec),
                               f"the branches decoded are {_CENTER_BRANCHES} (name: channels)")
        branches.append((str(name), int(spec["out_channels"]), int(spec["num_conv"])))
    for key in ("BN_EPS", "BN_MOM"):
        if key in head:
            raise _unsupported(f"{where}.{key}", head[key], "the head's BatchNorm has PyTorch's defaults")
    post = _get(head, "POST_PROCESSING", where)
    nms = _get(post, "NMS_CONFIG", f"{where}.POST_PROCESSING")
    if nms.get("NMS_TYPE") != "nms_gpu":
        raise _unsupported(f"{where}.POST_PROCESSING.NMS_CONFIG.NMS_TYPE", nms.get("NMS_TYPE"),
                           "rotated BEV NMS per class group (nms_gpu) is implemented; circle_nms is not")
    config = CenterHeadConfig(
        class_names_each_head=groups, shared_conv_channel=int(_get(head, "SHARED_CONV_CHANNEL", where)),
        use_bias_before_norm=bool(head.get("USE_BIAS_BEFORE_NORM", False)),
        num_hm_conv=int(_get(head, "NUM_HM_CONV", where)), head_dict=tuple(branches), head_order=order,
        max_obj_per_sample=int(_get(post, "MAX_OBJ_PER_SAMPLE", f"{where}.POST_PROCESSING")),
        post_center_limit_range=tuple(float(v) for v in _get(post, "POST_CENTER_LIMIT_RANGE",
                                                               f"{where}.POST_PROCESSING")))
    stride = int(_get(_get(head, "TARGET_ASSIGNER_CONFIG", where), "FEATURE_MAP_STRIDE",
                      f"{where}.TARGET_ASSIGNER_CONFIG"))
    nms_where = f"{where}.POST_PROCESSING.NMS_CONFIG"
    post_config = PostProcessConfig(score_threshold=float(_get(post, "SCORE_THRESH", f"{where}.POST_PROCESSING")),
                                    pre_nms_top_k=int(_get(nms, "NMS_PRE_MAXSIZE", nms_where)),
                                    nms_iou=float(_get(nms, "NMS_THRESH", nms_where)),
                                    max_detections=int(_get(nms, "NMS_POST_MAXSIZE", nms_where)))
    return config, stride, post_config


def detector_config_from_openpcdet(cfg: dict, name: str) -> DetectorConfig:
    """The :class:`DetectorConfig` of a merged OpenPCDet config (:func:`read_openpcdet_yaml`)."""
    class_names = tuple(str(c) for c in _get(cfg, "CLASS_NAMES", "config"))
    data = _get(cfg, "DATA_CONFIG", "config")
    model = _get(cfg, "MODEL", "config")
    voxel = _voxel_config(data)
    backbone, bev_channels = _backbone(model)
    neck = _neck(model)
    head_name, head = _module(model, "DENSE_HEAD")
    if head_name is None:
        raise OpenPCDetConfigError("MODEL.DENSE_HEAD is missing")
    if head_name == "CenterHead":
        center, stride, post = _center_head(head, class_names)
        config = DetectorConfig(name=name, voxel=voxel, backbone=backbone, neck=neck, head=center, anchors=(),
                                post=post, point_columns=_point_columns(data), feature_map_stride=stride)
    else:
        anchors, stride, direction = _anchor_head(head, class_names)
        config = DetectorConfig(name=name, voxel=voxel, backbone=backbone, neck=neck, head=AnchorHeadConfig(),
                                anchors=anchors, post=_post(model, direction), point_columns=_point_columns(data),
                                feature_map_stride=stride)
    _check_shapes(config, bev_channels)
    return config


def _check_shapes(config: DetectorConfig, bev_channels: int) -> None:
    """What OpenPCDet would only find at run time: the BEV width HeightCompression declares, and a head map whose
    size is the anchors' grid."""
    gx, gy, gz = config.voxel.grid_size
    if isinstance(config.backbone, SparseBackboneConfig):
        from .sparse_backbone import VoxelBackBone8x

        built = VoxelBackBone8x(config.backbone, config.point_features, config.voxel.grid_size).bev_channels
        if built != bev_channels:
            raise OpenPCDetConfigError(f"MODEL.MAP_TO_BEV.NUM_BEV_FEATURES is {bev_channels}, but the backbone gives "
                                       f"{built} on this grid ({gz + 1} z cells)")
        bev_stride = 8
    else:
        bev_stride = 1
    neck = config.neck
    head_stride = bev_stride * neck.layer_strides[0] // neck.upsample_strides[0]
    if head_stride != config.feature_map_stride:
        raise OpenPCDetConfigError(f"the head's feature_map_stride is {config.feature_map_stride}, but its map has "
                                   f"stride {head_stride} against the voxel grid")


def openpcdet_source(path: str | Path) -> dict[str, str]:
    """Where a model came from, for the file's metadata: the config's name and the sha256 of its text."""
    path = Path(path)
    return {"openpcdet_config": path.name, "openpcdet_config_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def build_model_from_openpcdet(config_path: str | Path, checkpoint: str | Path | None = None, seed: int = 0):
    """The detector an OpenPCDet YAML config describes, with the checkpoint's ``model_state`` loaded strictly
    (:class:`~tadp.models.build.CheckpointError` names missing and unexpected keys and shape mismatches); without
    a checkpoint, a fixed-seed initialisation. Returned in eval mode."""
    from .build import build_model

    config_path = Path(config_path)
    config = detector_config_from_openpcdet(read_openpcdet_yaml(config_path), config_path.stem)
    return build_model(config, checkpoint, seed=seed)

