"""Users' own OpenPCDet models: their YAML configs read as OpenPCDet reads them, their checkpoints loaded
strictly, the pillar feature net against a loop written from OpenPCDet's definitions, and the exported files held
to parity on real frames and served.

The configs are OpenPCDet's own (``../shared/reference/openpcdet``, unchanged); the checkpoints are laid out
key for key as OpenPCDet's models (:mod:`openpcdet_layouts`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from tadp.cli import main as cli_main
from tadp.export.parity import robustness_clouds, run_parity
from tadp.models.build import CheckpointError, load_checkpoint
from tadp.models.config import PillarVFEConfig, SparseBackboneConfig
from tadp.models.openpcdet import (OpenPCDetConfigError, build_model_from_openpcdet, detector_config_from_openpcdet,
                                   read_openpcdet_yaml)
from tadp.runtime.detector import Detector
from tadp.service.app import create_app
from tadp.service.settings import Settings
from openpcdet_layouts import pointpillar_state_dict, save_openpcdet_checkpoint, second_state_dict
from support import load_frame

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "openpcdet"
CFGS = REFERENCE / "cfgs"
KITTI_CONFIGS = {"second": (CFGS / "kitti_models" / "second.yaml", second_state_dict),
                 "pointpillar": (CFGS / "kitti_models" / "pointpillar.yaml", pointpillar_state_dict)}

needs_reference = pytest.mark.skipif(not CFGS.is_dir(), reason=f"OpenPCDet's configs are not at {REFERENCE}")
pytestmark = needs_reference


def test_second_config_merges_its_dataset_base():
    config = detector_config_from_openpcdet(read_openpcdet_yaml(KITTI_CONFIGS["second"][0]), "second")
    assert config.class_names == ("Car", "Pedestrian", "Cyclist")
    assert config.voxel.point_range == (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)  # from kitti_dataset.yaml
    assert config.voxel.voxel_size == (0.05, 0.05, 0.1) and config.voxel.grid_size == (1408, 1600, 40)
    assert (config.voxel.max_points_per_voxel, config.voxel.max_voxels_train, config.voxel.max_voxels_infer) == (
        5, 16000, 40000)
    assert config.point_columns == ("x", "y", "z", "intensity")
    assert isinstance(config.backbone, SparseBackboneConfig) and config.feature_map_stride == 8
    assert config.bev_shape == (200, 176)
    ped = config.anchors[1]
    assert (ped.class_name, ped.size, ped.rotations, ped.bottom_height) == ("Pedestrian", (0.8, 0.6, 1.73),
                                                                            (0.0, 1.57), -0.6)
    post = config.post
    assert (post.score_threshold, post.pre_nms_top_k, post.nms_iou, post.max_detections) == (0.1, 4096, 0.01, 500)
    assert (post.dir_offset, post.dir_limit_offset, post.num_dir_bins) == (0.78539, 0.0, 2)


def test_pointpillar_config_overrides_the_base():
    config = detector_config_from_openpcdet(read_openpcdet_yaml(KITTI_CONFIGS["pointpillar"][0]), "pointpillar")
    assert config.voxel.point_range == (0.0, -39.68, -3.0, 69.12, 39.68, 1.0)  # its own, not the base's
    assert config.voxel.voxel_size == (0.16, 0.16, 4.0) and config.voxel.grid_size == (432, 496, 1)
    assert config.voxel.max_points_per_voxel == 32
    assert config.backbone == PillarVFEConfig(num_filters=(64,), use_norm=True, with_distance=False,
                                              use_absolute_xyz=True)
    assert config.feature_map_stride == 2 and config.bev_shape == (248, 216)
    assert config.neck.layer_nums == (3, 5, 5) and config.neck.upsample_strides == (1, 2, 4)


def _edited(tmp_path, name: str, edit) -> Path:
    """A copy of an OpenPCDet config with ``edit(dict)`` applied, its base config beside it."""
    import yaml

    source = KITTI_CONFIGS[name][0]
    data = yaml.safe_load(source.read_text())
    edit(data)
    (tmp_path / "cfgs" / "dataset_configs").mkdir(parents=True, exist_ok=True)
    base = CFGS / "dataset_configs" / "kitti_dataset.yaml"
    (tmp_path / "cfgs" / "dataset_configs" / base.name).write_text(base.read_text())
    path = tmp_path / "cfgs" / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["MODEL"]["VFE"].update(NAME="DynamicMeanVFE"),
     r"MODEL.VFE.NAME 'DynamicMeanVFE' is not supported. Supported modules: VFE: MeanVFE, PillarVFE"),
    (lambda d: d["MODEL"]["DENSE_HEAD"].update(NAME="AnchorHeadMulti"), r"DENSE_HEAD.NAME 'AnchorHeadMulti'"),
    (lambda d: d["MODEL"]["POST_PROCESSING"]["NMS_CONFIG"].update(MULTI_CLASSES_NMS=True), r"MULTI_CLASSES_NMS"),
    (lambda d: d["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"].reverse(), r"must be CLASS_NAMES"),
    (lambda d: d["MODEL"]["MAP_TO_BEV"].update(NUM_BEV_FEATURES=128), r"NUM_BEV_FEATURES is 128, but the backbone gives "
                                                                     r"256"),
    (lambda d: d["DATA_CONFIG"].update(_BASE_CONFIG_="cfgs/dataset_configs/nowhere.yaml"), r"nowhere.yaml' not found"),
    (lambda d: d["MODEL"].pop("BACKBONE_2D"), r"MODEL.BACKBONE_2D is missing"),
])
def test_what_cannot_be_built_exactly_is_refused_by_name(tmp_path, edit, message):
    with pytest.raises(OpenPCDetConfigError, match=message):
        build_model_from_openpcdet(_edited(tmp_path, "second", edit))


@pytest.mark.parametrize("name", KITTI_CONFIGS)
def test_openpcdet_checkpoints_load_strictly(tmp_path, name):
    config_path, layout = KITTI_CONFIGS[name]
    state = layout()
    checkpoint = tmp_path / f"{name}.pth"
    save_openpcdet_checkpoint(state, checkpoint)
    model = build_model_from_openpcdet(config_path, checkpoint)
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    for key, value in state.items():
        assert torch.equal(loaded[key], value), key
    missing = dict(state)
    missing.pop(next(k for k in state if k.endswith("conv_cls.weight")))
    with pytest.raises(CheckpointError, match=r"missing \['dense_head.conv_cls.weight'\]"):
        load_checkpoint(model, missing)
    with pytest.raises(CheckpointError, match=r"unexpected \['dense_head.conv_iou.weight'\]"):
        load_checkpoint(model, {**state, "dense_head.conv_iou.weight": torch.zeros(1)})
    car_only = {**state, "dense_head.conv_cls.weight": state["dense_head.conv_cls.weight"][:2]}
    with pytest.raises(CheckpointError, match=r"size mismatch for dense_head.conv_cls.weight"):
        load_checkpoint(model, car_only)


def _pillar_reference(points: np.ndarray, config, state: dict[str, torch.Tensor]) -> np.ndarray:
    """OpenPCDet's PointPillars input stage written out from its definitions, in float64, one pillar at a time:
    the voxel generator (points in range, a pillar's first 32 points in input order, pillars in order of first
    appearance), PillarVFE's decorations and its PFN layer (linear, eval BatchNorm, ReLU, max over the 32 slots
    padding included), and PointPillarScatter. Returns the BEV map ``[64, ny, nx]``."""
    voxel = config.voxel
    low, high = np.float32(voxel.point_range[:3]), np.float32(voxel.point_range[3:])
    size = np.float32(voxel.voxel_size)
    nx, ny, _ = voxel.grid_size
    slots = voxel.max_points_per_voxel
    pillars: dict[tuple[int, int], list[np.ndarray]] = {}
    for p in points:  # float32, as the generator compares and divides
        if not (np.all(p[:3] >= low) and np.all(p[:3] < high)):
            continue
        x, y = (int(v) for v in np.floor((p[:2] - low[:2]) / size[:2]))
        kept = pillars.setdefault((x, y), [])
        if len(kept) < slots:
            kept.append(p.astype(np.float64))
    weight = state["vfe.pfn_layers.0.linear.weight"].double().numpy()
    norm = {k: state[f"vfe.pfn_layers.0.norm.{k}"].double().numpy()
            for k in ("weight", "bias", "running_mean", "running_var")}
    bev = np.zeros((weight.shape[0], ny, nx))
    for (x, y), kept in list(pillars.items())[:voxel.max_voxels_infer]:
        pts = np.stack(kept)
        decorated = np.zeros((slots, 10))
        centre = np.array([x, y, 0]) * size.astype(np.float64) + size / 2.0 + low.astype(np.float64)
        decorated[:len(pts)] = np.concatenate([pts, pts[:, :3] - pts[:, :3].mean(axis=0), pts[:, :3] - centre],
                                              axis=1)
        h = decorated @ weight.T
        h = (h - norm["running_mean"]) / np.sqrt(norm["running_var"] + 1e-3) * norm["weight"] + norm["bias"]
        bev[:, y, x] = np.maximum(h, 0).max(axis=0)
    return bev


def test_pillar_net_and_scatter_match_openpcdets_definitions(kitti_dir):
    config_path, layout = KITTI_CONFIGS["pointpillar"]
    state = layout()
    model = build_model_from_openpcdet(config_path, state)
    points = load_frame(kitti_dir, "000008")
    # Enough points that some pillars overflow their 32 slots: a dense patch in front of the car.
    points = points[(points[:, 0] > 5) & (points[:, 0] < 25) & (np.abs(points[:, 1]) < 8)]
    with torch.no_grad():
        features, coords = model.voxelize(torch.from_numpy(points))
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        bev = model.bev_map(features, indices, 1)[0].double().numpy()
    counts = np.bincount(np.ravel_multi_index(coords[:, 1:].numpy().T, (496, 432)), minlength=1)
    assert counts.max() == 1  # one pillar per cell
    expected = _pillar_reference(points, model.config, state)
    assert int((np.abs(expected).sum(axis=0) > 0).sum()) == len(coords)
    np.testing.assert_allclose(bev, expected, rtol=0, atol=1e-4 * max(1.0, np.abs(expected).max()))
    overflowing = (features[:, -1].abs().sum(dim=1) > 0).sum()  # the 32nd slot taken
    assert overflowing > 0


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each KITTI config exported through the CLI with an OpenPCDet-layout checkpoint: name -> (onnx, checkpoint)."""
    root = tmp_path_factory.mktemp("openpcdet")
    files = {}
    for name, (config_path, layout) in KITTI_CONFIGS.items():
        checkpoint = root / f"{name}.pth"
        save_openpcdet_checkpoint(layout(), checkpoint)
        onnx = root / f"{name}.onnx"
        assert cli_main(["export", "--openpcdet-config", str(config_path), "--checkpoint", str(checkpoint),
                         "--out", str(onnx)]) == 0
        files[name] = (onnx, checkpoint)
    return files


@pytest.mark.parametrize("name", KITTI_CONFIGS)
def test_exported_file_passes_parity_on_real_frames(exported, kitti_dir, name):
    onnx, checkpoint = exported[name]
    frames = {f: load_frame(kitti_dir, f) for f in ("000002", "000005")}  # export traced a generated scan
    stress = robustness_clouds(frames["000002"], np.random.default_rng(0))
    clouds = frames | {k: stress[k] for k in ("empty", "one point", "NaN and Inf values")}
    report = run_parity(onnx, clouds, checkpoint=checkpoint, threads=2)
    assert report.ok, report.summary()
    boxes = {c.name: c.boxes_torch for c in report.clouds}
    assert boxes["000002"] > 10 and boxes["000005"] > 10  # the comparison is about real detections
    meta = Detector(onnx, threads=1).metadata
    assert meta.class_names == ("Car", "Pedestrian", "Cyclist")
    assert json.loads(meta.raw["tadp.source"])["openpcdet_config"] == f"{name}.yaml"
    assert json.loads(meta.raw["tadp.point_columns"]) == ["x", "y", "z", "intensity"]
    assert meta.nms_iou == 0.01 and meta.max_detections == 500 and meta.pre_nms_top_k == 4096


def test_parity_refuses_a_different_config(exported, capsys):
    onnx, checkpoint = exported["pointpillar"]
    with pytest.raises(SystemExit, match="was not exported from"):
        cli_main(["parity", "--onnx", str(onnx), "--checkpoint", str(checkpoint), "--openpcdet-config",
                  str(KITTI_CONFIGS["second"][0]), "--frames"])


def test_service_and_torch_backend_serve_an_openpcdet_file(exported, kitti_dir, tmp_path):
    onnx, checkpoint = exported["pointpillar"]
    frame = load_frame(kitti_dir, "000003")
    settings = Settings(model_path=str(onnx), threads=1, max_body_bytes=8 * 1024 * 1024, max_points=400_000)
    with TestClient(create_app(settings)) as client:
        info = client.get("/v1/model").json()
        assert info["metadata"]["tadp.preset"] == "pointpillar"
        response = client.post("/detect", content=frame.tobytes(),
                               headers={"Content-Type": "application/octet-stream"})
        assert response.status_code == 200, response.text
        served = response.json()["boxes"]
    assert served and {b["label"] for b in served} <= {"Car", "Pedestrian", "Cyclist"}
    # The PyTorch model of the same config and checkpoint, through tadp detect's torch backend, agrees.
    out = tmp_path / "torch.json"
    assert cli_main(["detect", str(kitti_dir / "velodyne" / "000003.bin"), "--backend", "torch",
                     "--openpcdet-config", str(KITTI_CONFIGS["pointpillar"][0]), "--checkpoint", str(checkpoint),
                     "--json", str(out)]) == 0
    reference = json.loads(out.read_text())
    assert reference["backend"] == "torch" and reference["model"] == "torch:pointpillar.yaml"
    reference_boxes = reference["results"][0]["boxes"]
    assert len(reference_boxes) == len(served)
    for a, b in zip(sorted(served, key=lambda b: -b["score"]), sorted(reference_boxes, key=lambda b: -b["score"])):
        assert a["label"] == b["name"] and math.isclose(a["score"], b["score"], abs_tol=1e-4)
        assert math.isclose(a["x"], b["x"], abs_tol=1e-3) and math.isclose(a["y"], b["y"], abs_tol=1e-3)
