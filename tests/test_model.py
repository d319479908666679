"""The detector presets on real frames: stage shape contracts, determinism, gradients, checkpoint loading."""

from __future__ import annotations

import math

import pytest
import torch

from tadp.models import CheckpointError, build_model, preset
from openpcdet_layouts import second_state_dict
from support import FRAMES, load_frame

PRESET_NAMES = ["tiny", "second_kitti_car", "second_tadh_kitti_car", "tadp_kitti_car"]
# The small preset runs every real frame; the full-size ones (2-4 s per frame in eager) the three regimes of them:
# the camera's field of view, a full sweep under the voxel cap, and one at the cap (40,000 voxels).
REGIME_FRAMES = ("000008", "000002", "000005")


@pytest.fixture(scope="module")
def models():
    torch.set_num_threads(2)
    return {name: build_model(name) for name in PRESET_NAMES}


def check_detections(boxes, scores, labels, config):
    m = len(scores)
    assert boxes.shape == (m, 7) and scores.shape == (m,) and labels.shape == (m,)
    assert boxes.dtype == torch.float32 and labels.dtype == torch.int64
    assert m <= config.post.pre_nms_top_k
    assert torch.all(scores >= config.post.score_threshold) and torch.all(scores[:-1] >= scores[1:])
    assert torch.isfinite(boxes).all()


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_stage_shapes_on_real_frames(models, kitti_dir, name):
    model = models[name]
    config = model.config
    h, w = config.bev_shape
    anchors_per_cell = sum(len(a.rotations) for a in config.anchors)
    with torch.no_grad():
        for frame in FRAMES if name == "tiny" else REGIME_FRAMES:
            points = torch.from_numpy(load_frame(kitti_dir, frame))
            features, coords = model.voxelize(points)
            assert features.shape[1] == 4 and coords.shape == (len(features), 3)
            indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
            bev = model.bev_map(features, indices, 1)
            assert bev.shape == (1, config.backbone.out_channels * 2, h, w)
            neck, geometric = model.neck(bev)
            assert neck.shape[-2:] == (h, w)
            assert (geometric is None) == (config.neck.__class__.__name__ == "SecondNeckConfig")
            maps = model.head(neck, geometric)
            assert maps.cls_probs.shape == (1, anchors_per_cell * len(config.class_names), h, w)
            assert maps.box.shape == (1, anchors_per_cell * 7, h, w)
            assert maps.dir.shape == (1, anchors_per_cell * config.post.num_dir_bins, h, w)
            assert (maps.iou is None) == (name == "second_kitti_car")
            assert torch.all((maps.cls_probs >= 0) & (maps.cls_probs <= 1))
            check_detections(*model.decode(maps).__dict__.values(), config)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_empty_cloud(models, name):
    with torch.no_grad():
        boxes, scores, labels = models[name].predict(torch.zeros(0, 4))
    check_detections(boxes, scores, labels, models[name].config)


@pytest.mark.parametrize("name", ["tiny", "tadp_kitti_car"])
def test_eval_is_deterministic(models, kitti_dir, name):
    points = torch.from_numpy(load_frame(kitti_dir, "000008"))
    with torch.no_grad():
        a = models[name].maps_for_points(points)
        b = models[name].maps_for_points(points)
    for x, y in zip(a.__dict__.values(), b.__dict__.values()):
        assert (x is None and y is None) or torch.equal(x, y)


def test_decode_finds_planted_detections():
    """Plant high scores at known anchors and check the decoded boxes against hand-computed ones."""
    model = build_model("tiny")
    h, w = model.config.bev_shape
    maps = model.maps_for_points(torch.zeros(0, 4))
    with torch.no_grad():
        maps.cls_probs.zero_()
        maps.box.zero_()
        maps.iou.fill_(1.0)  # perfect predicted IoU: no rectification
        maps.cls_probs[0, 1, 3, 5] = 0.9  # anchor 1 (yaw pi/2) at row 3, column 5
        maps.cls_probs[0, 0, 7, 2] = 0.6
        maps.dir.zero_()
        maps.dir[0, 2 + 1, 3, 5] = 5.0  # anchor 1 picks direction bin 1
    det = model.decode(maps)
    assert det.scores.tolist() == pytest.approx([0.9, 0.6])
    x0, y0, _, x1, y1, _ = model.config.voxel.point_range
    expected_xy = [[x0 + 5 * (x1 - x0) / (w - 1), y0 + 3 * (y1 - y0) / (h - 1)],
                   [x0 + 2 * (x1 - x0) / (w - 1), y0 + 7 * (y1 - y0) / (h - 1)]]
    torch.testing.assert_close(det.boxes[:, :2], torch.tensor(expected_xy))
    # With dir_offset pi/4, bin 0 covers [pi/4, 5pi/4) and bin 1 [5pi/4, 9pi/4) (OpenPCDet's decoding): the pi/2
    # anchor with bin 1 heads 3pi/2, the yaw-0 anchor with bin 0 heads pi.
    assert det.boxes[0, 6].item() == pytest.approx(math.pi / 2 + math.pi, abs=1e-5)
    assert det.boxes[1, 6].item() == pytest.approx(math.pi, abs=1e-5)


def test_predict_samples_the_deformable_convs_only_where_it_decodes(kitti_dir):
    """predict() leaves TADH's deformable box and direction convolutions to the decoded anchors; its detections
    must be those decoded from the dense maps: the same anchors, scores and labels, the boxes up to float
    rounding. Class biases raised so that the whole top-K passes the threshold, deformable weights and offsets
    randomised so that no tap is the identity."""
    torch.manual_seed(0)
    model = build_model("tiny")
    head = model.dense_head
    with torch.no_grad():
        head.conv_cls.bias += 8.0
        head.fc_cls.bias += 8.0
        for conv in (head.fc_box, head.deform_box, head.deform_dir):
            conv.weight.normal_(0, 0.3)
    points = torch.from_numpy(load_frame(kitti_dir, "000008"))
    with torch.no_grad():
        maps = model.maps_for_points(points, defer_deformable=True)
        assert maps.box is None and maps.dir is None and maps.deferred is not None
        boxes, scores, labels = model.predict(points)
        dense = model.decode(model.maps_for_points(points))
    assert len(scores) == model.config.post.pre_nms_top_k
    torch.testing.assert_close(scores, dense.scores, rtol=0, atol=0)
    torch.testing.assert_close(labels, dense.labels, rtol=0, atol=0)
    torch.testing.assert_close(boxes, dense.boxes, rtol=1e-5, atol=1e-5)


def test_every_parameter_gets_a_gradient(kitti_dir):
    model = build_model("tiny").train()
    clouds = [torch.from_numpy(load_frame(kitti_dir, f)) for f in ("000008", "000003")]
    maps = model(clouds)
    assert maps.cls_probs.shape[0] == 2
    loss = sum(t.square().mean() for t in maps.__dict__.values() if t is not None)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, f"no gradient for {missing}"


def test_loads_openpcdet_second_checkpoint(tmp_path, kitti_dir):
    state = second_state_dict(num_classes=1)  # OpenPCDet SECOND with a car-only head
    path = tmp_path / "second_car.pth"
    torch.save({"model_state": state, "epoch": 80, "global_step": None}, path)
    model = build_model("second_kitti_car", checkpoint=path)
    for key, value in state.items():
        assert torch.equal(model.state_dict()[key], value), key
    # spconv 1.x layout ([kz, ky, kx, Cin, Cout]) loads to the same weights.
    legacy = {k: (v.permute(1, 2, 3, 4, 0) if k.startswith("backbone_3d") and v.ndim == 5 else v)
              for k, v in state.items()}
    torch.save({"model_state": legacy}, tmp_path / "legacy.pth")
    legacy_model = build_model("second_kitti_car", checkpoint=tmp_path / "legacy.pth")
    points = torch.from_numpy(load_frame(kitti_dir, "000008"))
    with torch.no_grad():
        a, b = model.maps_for_points(points), legacy_model.maps_for_points(points)
    assert torch.equal(a.box, b.box)


def test_safetensors_round_trip_and_mismatch_errors(tmp_path):
    from safetensors.torch import save_file

    model = build_model("tiny", seed=3)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp_path / "tiny.safetensors"))
    loaded = build_model("tiny", checkpoint=tmp_path / "tiny.safetensors")
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    with pytest.raises(CheckpointError, match="missing"):
        build_model("second_kitti_car", checkpoint=tmp_path / "tiny.safetensors")


def test_config_json_round_trip():
    from tadp.models import DetectorConfig

    for name in PRESET_NAMES:
        config = preset(name)
        assert DetectorConfig.from_dict(__import__("json").loads(config.to_json())) == config


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset"):
        preset("pointpillars")
