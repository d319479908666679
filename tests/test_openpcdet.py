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
from tadp.core.kitti import Calibration, fov_mask
from tadp.export.parity import robustness_clouds, run_parity
from tadp.models.build import CheckpointError, load_checkpoint
from tadp.models.config import PillarVFEConfig, SparseBackboneConfig
from tadp.models.openpcdet import (OpenPCDetConfigError, build_model_from_openpcdet, detector_config_from_openpcdet,
                                   read_openpcdet_yaml)
from tadp.runtime.detector import Detector
from tadp.service.app import create_app
from tadp.service.settings import Settings
from openpcdet_layouts import (centerpoint_state_dict, pointpillar_state_dict, save_openpcdet_checkpoint,
                               second_state_dict)
from support import load_frame

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "openpcdet"
CFGS = REFERENCE / "cfgs"
KITTI_CONFIGS = {"second": (CFGS / "kitti_models" / "second.yaml", second_state_dict),
                 "pointpillar": (CFGS / "kitti_models" / "pointpillar.yaml", pointpillar_state_dict)}

CENTERPOINT_CONFIGS = {
    "nuscenes": (CFGS / "nuscenes_models" / "cbgs_voxel0075_res3d_centerpoint.yaml",
                 lambda: centerpoint_state_dict("nuscenes")),
    "waymo": (CFGS / "waymo_models" / "centerpoint_without_resnet.yaml", lambda: centerpoint_state_dict("waymo")),
}
ALL_CONFIGS = {**KITTI_CONFIGS, **CENTERPOINT_CONFIGS}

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


def test_centerpoint_configs():
    nus = detector_config_from_openpcdet(read_openpcdet_yaml(CENTERPOINT_CONFIGS["nuscenes"][0]), "nus")
    assert nus.point_columns == ("x", "y", "z", "intensity", "timestamp")
    assert nus.voxel.grid_size == (1440, 1440, 40) and nus.voxel.max_points_per_voxel == 10
    assert nus.voxel.max_voxels_infer == 160000 and nus.bev_shape == (180, 180)
    assert nus.backbone == SparseBackboneConfig(channels=(16, 32, 64, 128), out_channels=128, residual=True)
    assert nus.head.class_names_each_head == (("car",), ("truck", "construction_vehicle"), ("bus", "trailer"),
                                              ("barrier",), ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"))
    assert nus.box_size == 9 and nus.nms_groups == ((0,), (1, 2), (3, 4), (5,), (6, 7), (8, 9))
    assert (nus.post.score_threshold, nus.post.nms_iou, nus.post.max_detections) == (0.1, 0.2, 83)
    assert nus.head.post_center_limit_range == (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    waymo = detector_config_from_openpcdet(read_openpcdet_yaml(CENTERPOINT_CONFIGS["waymo"][0]), "waymo")
    assert waymo.point_columns == ("x", "y", "z", "intensity", "elongation")
    assert waymo.backbone == SparseBackboneConfig() and waymo.box_size == 7
    assert waymo.voxel.grid_size == (1504, 1504, 40) and waymo.nms_groups == ((0, 1, 2),)
    assert (waymo.post.nms_iou, waymo.post.max_detections, waymo.post.pre_nms_top_k) == (0.7, 500, 4096)


@pytest.mark.parametrize("name", ALL_CONFIGS)
def test_openpcdet_checkpoints_load_strictly(tmp_path, name):
    config_path, layout = ALL_CONFIGS[name]
    state = layout()
    checkpoint = tmp_path / f"{name}.pth"
    save_openpcdet_checkpoint(state, checkpoint)
    model = build_model_from_openpcdet(config_path, checkpoint)
    loaded = model.state_dict()
    assert set(loaded) == set(state)
    for key, value in state.items():
        assert torch.equal(loaded[key], value), key
    head_key = "dense_head.conv_cls.weight" if name in KITTI_CONFIGS else "dense_head.heads_list.0.hm.1.weight"
    missing = dict(state)
    missing.pop(head_key)
    with pytest.raises(CheckpointError, match=rf"missing \['{head_key}'\]"):
        load_checkpoint(model, missing)
    with pytest.raises(CheckpointError, match=r"unexpected \['dense_head.conv_iou.weight'\]"):
        load_checkpoint(model, {**state, "dense_head.conv_iou.weight": torch.zeros(1)})
    narrower = {**state, head_key: state[head_key][:0]}
    with pytest.raises(CheckpointError, match=rf"size mismatch for {head_key}"):
        load_checkpoint(model, narrower)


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


def with_time(frame: np.ndarray, seed: int) -> np.ndarray:
    """A KITTI frame as an N x 5 sweep: each point gets a time offset in [0, 0.45) s, as nuScenes' 10 merged
    sweeps carry (the fifth column of a Waymo cloud, the elongation, takes the same place)."""
    rng = np.random.default_rng(seed)
    return np.concatenate([frame, rng.uniform(0, 0.45, (len(frame), 1)).astype(np.float32)], axis=1)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each config exported through the CLI with an OpenPCDet-layout checkpoint: name -> (onnx, checkpoint)."""
    root = tmp_path_factory.mktemp("openpcdet")
    files = {}
    for name, (config_path, layout) in ALL_CONFIGS.items():
        checkpoint = root / f"{name}.pth"
        save_openpcdet_checkpoint(layout(), checkpoint)
        onnx = root / f"{name}.onnx"
        assert cli_main(["export", "--openpcdet-config", str(config_path), "--checkpoint", str(checkpoint),
                         "--out", str(onnx)]) == 0
        files[name] = (onnx, checkpoint)
    return files


@pytest.mark.parametrize("name", ALL_CONFIGS)
def test_exported_file_passes_parity_on_real_frames(exported, kitti_dir, name):
    onnx, checkpoint = exported[name]
    frame = load_frame(kitti_dir, "000002")  # export traced a generated scan
    if name in CENTERPOINT_CONFIGS:  # 360-degree models: the whole sweep, with a time column
        frame = with_time(frame, 2)
    else:  # OpenPCDet's KITTI models read the camera's field of view only (FOV_POINTS_ONLY in kitti_dataset.yaml)
        frame = frame[fov_mask(frame, Calibration.from_file(kitti_dir / "calib" / "000002.txt"))]
    stress = robustness_clouds(frame, np.random.default_rng(0))
    clouds = {"000002": frame} | {k: stress[k] for k in ("empty", "one point", "NaN and Inf values")}
    report = run_parity(onnx, clouds, checkpoint=checkpoint, threads=2)
    assert report.ok, report.summary()
    assert report.clouds[0].boxes_torch > 10  # the comparison is about real detections
    meta = Detector(onnx, threads=1).metadata
    config = detector_config_from_openpcdet(read_openpcdet_yaml(ALL_CONFIGS[name][0]), name)
    assert meta.class_names == config.class_names
    assert json.loads(meta.raw["tadp.source"])["openpcdet_config"] == ALL_CONFIGS[name][0].name
    assert meta.point_columns == config.point_columns
    assert meta.nms_groups == config.nms_groups
    assert (meta.nms_iou, meta.max_detections) == (config.post.nms_iou, config.post.max_detections)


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
        assert a["label"] == b["label"] and math.isclose(a["score"], b["score"], abs_tol=1e-4)
        assert math.isclose(a["x"], b["x"], abs_tol=1e-3) and math.isclose(a["y"], b["y"], abs_tol=1e-3)


def test_service_serves_centerpoint_with_velocity_from_n_by_5_clouds(exported, kitti_dir):
    onnx, _ = exported["nuscenes"]
    sweep = with_time(load_frame(kitti_dir, "000005"), 5)
    detector = Detector(onnx, threads=1)
    expected = detector.detect(sweep)
    settings = Settings(model_path=str(onnx), threads=1, max_body_bytes=8 * 1024 * 1024, max_points=400_000)
    octet = {"Content-Type": "application/octet-stream"}
    with TestClient(create_app(settings)) as client:
        response = client.post("/detect", content=sweep.tobytes(), headers=octet, params={"point_dim": 5})
        assert response.status_code == 200, response.text
        boxes = response.json()["boxes"]
        # A 4-value cloud cannot feed a model that reads a timestamp: a 422 that says so.
        short = client.post("/detect", content=sweep[:, :4].tobytes(), headers=octet)
        assert short.status_code == 422 and "point_dim must be at least 5" in short.json()["error"]["message"]
    assert len(boxes) == len(expected.array) > 0
    assert expected.array.shape[1] == 9
    names = {n for g in detector.metadata.nms_groups for n in (detector.metadata.class_names[i] for i in g)}
    assert {b["label"] for b in boxes} <= names
    assert all(b["vx"] is not None and b["vy"] is not None for b in boxes)
    np.testing.assert_allclose([b["vx"] for b in boxes], expected.array[:, 7], atol=1e-5)
    # Per-head NMS: no head keeps more than NMS_POST_MAXSIZE boxes.
    labels = np.array([detector.metadata.class_names.index(b["label"]) for b in boxes])
    for group in detector.metadata.nms_groups:
        assert np.isin(labels, group).sum() <= detector.metadata.max_detections


def test_residual_block_matches_dense_submanifold_definition():
    """OpenPCDet's SparseBasicBlock from the definition of a submanifold convolution: a dense 3x3x3 convolution of
    the zero-filled grid, read at the active sites only (float64)."""
    from tadp.models.ops.sparse import SparseConvTensor
    from tadp.models.sparse_backbone import SparseBasicBlock

    gen = torch.Generator().manual_seed(0)
    shape, channels = (6, 10, 12), 8
    flat = torch.randperm(shape[0] * shape[1] * shape[2], generator=gen)[:150]
    z, rest = flat // (shape[1] * shape[2]), flat % (shape[1] * shape[2])
    sites = torch.stack([torch.zeros_like(z), z, rest // shape[2], rest % shape[2]], dim=1).int()
    features = torch.randn(len(sites), channels, generator=gen)
    block = SparseBasicBlock(channels, "res1").eval()
    with torch.no_grad():
        for module in block.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_mean.normal_(0, 0.2, generator=gen)
                module.running_var.uniform_(0.5, 1.5, generator=gen)
                module.weight.uniform_(0.5, 1.5, generator=gen)
                module.bias.normal_(0, 0.2, generator=gen)
        got = block(SparseConvTensor(features, sites, list(shape), 1)).features.double()

    idx = sites[:, 1:].long()

    def subm(x: torch.Tensor, conv) -> torch.Tensor:
        dense = torch.zeros(1, channels, *shape, dtype=torch.float64)
        dense[0, :, idx[:, 0], idx[:, 1], idx[:, 2]] = x.t()
        weight = conv.weight.double().permute(0, 4, 1, 2, 3)  # [Cout, kz, ky, kx, Cin] -> [Cout, Cin, kz, ky, kx]
        out = torch.nn.functional.conv3d(dense, weight, conv.bias.double(), padding=1)
        return out[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()

    def bn(x: torch.Tensor, m) -> torch.Tensor:
        return (x - m.running_mean.double()) / torch.sqrt(m.running_var.double() + m.eps) * m.weight.double() \
            + m.bias.double()

    x = features.double()
    h = torch.relu(bn(subm(x, block.conv1), block.bn1))
    expected = torch.relu(bn(subm(h, block.conv2), block.bn2) + x)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-4)


def test_center_decoding_matches_openpcdets_definition():
    """decode_bbox_from_heatmap written as loops: per class the top K locations, then the top K over the group's
    classes; centre = ((cell + offset) * stride) * voxel size + range corner; sizes exp; yaw atan2(sin, cos);
    kept when score > threshold and the centre is inside the limit range."""
    from tadp.models.center_head import CenterMaps, decode_heatmaps
    from tadp.models.config import CenterHeadConfig

    rng = np.random.default_rng(0)
    config = CenterHeadConfig(class_names_each_head=(("a", "b"), ("c",)), max_obj_per_sample=6,
                              head_dict=(("center", 2, 2), ("center_z", 1, 2), ("dim", 3, 2), ("rot", 2, 2),
                                         ("vel", 2, 2)),
                              head_order=("center", "center_z", "dim", "rot", "vel"),
                              post_center_limit_range=(-5.0, -5.0, -3.0, 3.0, 5.0, 3.0))
    height, width, stride, voxel, corner, threshold = 5, 7, 8, (0.1, 0.2, 0.2), (-4.0, -3.0, -5.0), 0.3
    heatmaps = [torch.from_numpy(rng.uniform(0, 1, (1, c, height, width)).astype(np.float32)) for c in (2, 1)]
    regression = [torch.from_numpy(rng.normal(0, 1, (1, 10, height, width)).astype(np.float32)) for _ in range(2)]
    boxes, scores, labels = decode_heatmaps(CenterMaps(heatmaps, regression), config, voxel, corner, stride,
                                            threshold)
    expected = []
    offset = 0
    for hm, reg in zip(heatmaps, regression):
        hm, reg = hm[0].numpy().astype(np.float64), reg[0].numpy().astype(np.float64)
        candidates = []
        for c in range(hm.shape[0]):
            flat = hm[c].reshape(-1)
            for loc in np.argsort(-flat)[:6]:
                candidates.append((flat[loc], c, loc))
        for score, c, loc in sorted(candidates, key=lambda t: -t[0])[:6]:
            y, x = divmod(int(loc), width)
            r = reg[:, y, x]
            box = [((x + r[0]) * stride) * voxel[0] + corner[0], ((y + r[1]) * stride) * voxel[1] + corner[1], r[2],
                   *np.exp(r[3:6]), math.atan2(r[7], r[6]), r[8], r[9]]
            inside = all(config.post_center_limit_range[a] <= box[a] <= config.post_center_limit_range[a + 3]
                         for a in range(3))
            if score > threshold and inside:
                expected.append((score, c + offset, box))
        offset += hm.shape[0]
    assert len(expected) == len(boxes) > 0
    order = sorted(range(len(expected)), key=lambda i: (expected[i][1], -expected[i][0]))
    got_order = sorted(range(len(boxes)), key=lambda i: (int(labels[i]), -float(scores[i])))
    for i, j in zip(order, got_order):
        score, label, box = expected[i]
        assert int(labels[j]) == label and math.isclose(float(scores[j]), score, abs_tol=1e-6)
        np.testing.assert_allclose(boxes[j].numpy(), box, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ALL_CONFIGS)
def test_service_serves_every_openpcdet_file(exported, kitti_dir, name):
    onnx, _ = exported[name]
    frame = load_frame(kitti_dir, "000003")
    columns = 5 if name in CENTERPOINT_CONFIGS else 4
    if columns == 5:
        frame = with_time(frame, 3)
    settings = Settings(model_path=str(onnx), threads=1, max_body_bytes=8 * 1024 * 1024, max_points=400_000)
    with TestClient(create_app(settings)) as client:
        assert client.get("/readyz").json() == {"status": "ready"}
        response = client.post("/detect", content=frame.tobytes(), params={"point_dim": columns},
                               headers={"Content-Type": "application/octet-stream"})
    assert response.status_code == 200, response.text
    expected = Detector(onnx, threads=1).detect(frame)
    assert len(response.json()["boxes"]) == len(expected.array) > 0


def test_parity_accepts_label_flips_only_at_class_ties():
    from tadp.export.parity import _compare_labels

    # [1, A * C, H, W] with A = 1, C = 3 over a 1 x 2 map: anchor 0 has two classes tied within 1e-6.
    probs = np.array([[0.400000, 0.400001, 0.1], [0.2, 0.7, 0.1]], np.float32).T.reshape(1, 3, 1, 2)
    expected = np.array([1, 1])
    assert _compare_labels(np.array([0, 1]), expected, probs, 3, 1e-4).ok  # the tie may go either way
    assert not _compare_labels(np.array([1, 0]), expected, probs, 3, 1e-4).ok  # a decided label may not
