"""Training parts: the KITTI reader on real labels, the synthetic generator, targets, losses, a short run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from tadp.models.training.dataset import KittiDataset, augment
from tadp.models.training.losses import focal_loss, iou_loss, sine_difference, smooth_l1
from tadp.models.training.synth import (SYNTH_VERSION, _DIRECTIONS, _cast_box, _porous, _scene, generate_frame,
                                         primitive, write_dataset)
from tadp.core.geometry import bev_overlap
from tadp.models.training.targets import assign_targets, direction_targets
from tadp.core.kitti import Calibration, camera_to_lidar_boxes, difficulty, labels_text, read_labels
from support import FRAMES, load_frame


def points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    d = points[:, :3] - box[:3]
    c, s = math.cos(-box[6]), math.sin(-box[6])
    u, v = d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c
    return int(((abs(u) <= box[3] / 2) & (abs(v) <= box[4] / 2) & (abs(d[:, 2]) <= box[5] / 2)).sum())


def test_reader_boxes_hold_the_points_the_labels_imply(kitti_dir):
    """Each labelled car, converted camera -> LiDAR with its frame's calib, holds LiDAR points, many when it is
    near and unoccluded; the same box lifted by 1.5 heights holds far fewer (the conversion is right)."""
    cars = 0
    for frame in FRAMES:
        points = load_frame(kitti_dir, frame)
        calib = Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt")
        for obj in read_labels(kitti_dir / "label_2" / f"{frame}.txt"):
            if obj.type != "Car":
                continue
            box = camera_to_lidar_boxes(obj.camera_box[None], calib)[0]
            inside = points_in_box(points, box)
            shifted = box.copy()
            shifted[2] += 1.5 * box[5]
            assert inside > 5, (frame, obj.location)
            assert points_in_box(points, shifted) < inside / 3
            if np.hypot(*box[:2]) < 10 and obj.occluded == 0:
                assert inside > 500
            cars += 1
    assert cars == 11
    # mmdetection3d counts 377 points in 000000's pedestrian (SOURCES.md).
    calib = Calibration.from_file(kitti_dir / "calib" / "000000.txt")
    ped = [o for o in read_labels(kitti_dir / "label_2" / "000000.txt") if o.type == "Pedestrian"][0]
    assert abs(points_in_box(load_frame(kitti_dir, "000000"), camera_to_lidar_boxes(ped.camera_box[None], calib)[0])
               - 377) <= 2


def test_dataset_fov_crop_difficulty_and_ignored_classes(kitti_dir):
    # Every labelled car, rated or not (the difficulty rule has its own test in test_training_rules.py).
    dataset = KittiDataset(kitti_dir, similar={"Car": ("Van", "Truck")}, rated_only=False)
    sample = dataset[dataset.frames.index("000001")]
    assert len(sample.points) < len(load_frame(kitti_dir, "000001")) / 3  # camera FOV only
    assert len(sample.gt_boxes) == 1 and len(sample.ignore_boxes) == 1  # the Truck is ignored, not negative
    levels = [difficulty(o) for o in read_labels(kitti_dir / "label_2" / "000008.txt") if o.type == "Car"]
    assert levels == [-1, 1, -1, 1, 1, 0]  # truncated 0.88 / occluded 3 cars fall outside every level


def test_generator_is_deterministic_and_its_labels_are_consistent(tmp_path):
    a_points, a_labels = generate_frame(7)
    b_points, b_labels = generate_frame(7)
    assert a_labels and np.array_equal(a_points, b_points) and labels_text(a_labels) == labels_text(b_labels)
    assert generate_frame(8)[0].shape != a_points.shape or not np.array_equal(generate_frame(8)[0], a_points)
    write_dataset(tmp_path, 8, seed=3, progress=False)
    dataset = KittiDataset(tmp_path, fov_only=False)
    cars = occluded = 0
    for i in range(len(dataset)):
        sample = dataset[i]
        labels = read_labels(tmp_path / "label_2" / f"{dataset.frames[i]}.txt")
        for obj, box in zip([o for o in labels if o.type == "Car"], sample.gt_boxes):
            count = points_in_box(sample.points, box)
            assert count >= 5  # every labelled car has points
            cars += 1
            occluded += obj.occluded > 0
        for obj in labels:
            assert obj.type in ("Car", "Van", "Pedestrian", "Cyclist", "DontCare")
    assert cars > 20 and 0 < occluded < cars
    assert Calibration.from_file(tmp_path / "calib" / "000000.txt").P2[0, 0] == pytest.approx(721.5377)


def test_synth_keep_current_rewrites_only_a_stale_folder(tmp_path, capsys):
    from tadp.cli import main
    from tadp.models.training.synth import is_current

    out = tmp_path / "synth"
    command = ["synth", "--out", str(out), "--frames", "2", "--seed", "5", "--keep-current"]
    assert main(command) == 0 and is_current(out, 2, 5)
    first = out / "velodyne" / "000000.bin"
    written, stamp = first.read_bytes(), first.stat().st_mtime_ns
    assert main(command) == 0
    assert "already holds 2 frames" in capsys.readouterr().out and first.stat().st_mtime_ns == stamp
    # An older version's folder with a frame more: rewritten, the extra frame gone with it.
    (out / "SYNTH.txt").write_text("tadp synth generator version 4, seed 5, frames 3\n")
    for sub, suffix in (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt")):
        (out / sub / f"000002{suffix}").write_text("stale")
    assert not is_current(out, 2, 5)
    assert main(command) == 0 and is_current(out, 2, 5)
    assert sorted(p.name for p in (out / "velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    assert sorted(p.name for p in (out / "label_2").iterdir()) == ["000000.txt", "000001.txt"]
    assert first.read_bytes() == written  # the same seed gives the same scene


def test_occlusion_level_follows_visibility():
    """A car hidden behind another along the same ray gets a higher occlusion level than the one in front."""
    pairs = []
    for seed in range(200):
        _, labels = generate_frame(seed)
        cars = [o for o in labels if o.type == "Car"]
        for near in cars:
            for far in cars:
                same_bearing = abs(math.atan2(near.location[0], near.location[2])
                                   - math.atan2(far.location[0], far.location[2])) < 0.02
                if same_bearing and far.location[2] > near.location[2] + 6 and near.location[2] < 25:
                    pairs.append((near.occluded, far.occluded))
        if len(pairs) >= 3:
            break
    assert len(pairs) >= 3
    assert all(far >= near for near, far in pairs) and any(far > near for near, far in pairs), pairs


def test_porous_primitive_passes_some_rays_and_scatters_the_rest():
    """A solid 2 m cube 9 m ahead returns its front face; porous at 0.8, 48 % of its rays pass through and the
    others return from anywhere in the first 80 % of their chord."""
    cube = primitive(10.0, 0.0, -0.5, 2.0, 2.0, 2.0, 0.0, 0.3, porosity=0.8)
    columns, t, hit, chord = _cast_box(cube)
    forward = _DIRECTIONS[:, columns, 0]
    assert hit.sum() > 300
    np.testing.assert_allclose((t * forward)[hit], 9.0, atol=1e-9)  # every ray enters through the front face
    assert np.all(chord[hit] > 0) and np.all(chord[hit] <= 2 * math.sqrt(3) + 1e-9) and np.all(chord[~hit] == 0)
    depth, kept = _porous(t, hit, chord, 0.8, np.random.default_rng(0))
    assert not np.any(kept & ~hit) and np.all(np.isinf(depth[~kept]))
    assert abs((hit.sum() - kept.sum()) / hit.sum() - 0.48) < 0.05
    share = (depth[kept] - t[kept]) / (0.8 * chord[kept])  # uniform on [0, 1], not a surface
    assert share.min() >= 0 and share.max() <= 1 + 1e-9
    assert abs(share.mean() - 0.5) < 0.03 and abs(share.std() - 1 / math.sqrt(12)) < 0.02
    solid_depth, solid_kept = _porous(t, hit, chord, 0.0, np.random.default_rng(0))
    assert np.array_equal(solid_kept, hit) and np.array_equal(solid_depth[hit], t[hit])


def test_each_laser_is_off_its_nominal_elevation_by_one_error_per_frame(monkeypatch):
    """Generator version 6: a frame is version 5's with each point turned in elevation by its laser's
    calibration error (one draw per laser and frame, 0.2 degrees), its range and reflectance unchanged. (Its
    labels count the turned points, so a car whose few points leave its box can lose its label.)"""
    from tadp.models.training import synth

    def elevations(points):
        return np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1))

    turned = {seed: generate_frame(seed) for seed in (11, 12)}
    monkeypatch.setattr(synth, "BEAM_ELEVATION_ERROR", 0.0)
    errors = {}
    for seed, (points, _) in turned.items():
        nominal, _ = generate_frame(seed)
        assert points.shape == nominal.shape
        np.testing.assert_array_equal(points[:, 3], nominal[:, 3])
        np.testing.assert_allclose(np.linalg.norm(points[:, :3], axis=1), np.linalg.norm(nominal[:, :3], axis=1),
                                   rtol=1e-5, atol=1e-5)
        beam = np.abs(elevations(nominal)[:, None] - synth.ELEVATIONS[None, :]).argmin(axis=1)
        shift = elevations(points) - elevations(nominal)
        errors[seed] = np.full(len(synth.ELEVATIONS), np.nan)
        for b in np.unique(beam):
            assert np.ptp(shift[beam == b]) < 2e-5  # one error per laser (float32 rounding aside)
            errors[seed][b] = np.median(shift[beam == b])
        assert np.isfinite(errors[seed]).sum() > 50 and 0.1 < np.degrees(np.nanstd(errors[seed])) < 0.3
    both = np.isfinite(errors[11]) & np.isfinite(errors[12])
    assert abs(np.corrcoef(errors[11][both], errors[12][both])[0, 1]) < 0.5  # drawn again for every frame


def test_hard_negatives_stand_clear_of_labelled_objects_and_are_car_sized():
    """Hedges, low walls, furniture and car-sized boxes never overlap a labelled object in bird's-eye view (a
    negative inside a car's box would teach the wrong thing), and car-sized ones are among them."""
    counts, car_sized = [], 0
    for seed in range(12):
        _, objects, static, negatives = _scene(np.random.default_rng(seed))
        counts.append(len(negatives))
        parts = np.stack([static[i][:7] for i in negatives])
        car_sized += int(np.sum((parts[:, 3] >= 2.0) & (parts[:, 4] >= 1.4) & (parts[:, 5] >= 0.4)
                                & (parts[:, 5] <= 2.6)))
        if objects:
            assert bev_overlap(parts, np.stack([o.box for o in objects])).max() == 0
    assert np.mean(counts) > 10 and car_sized >= 6


def test_generator_fills_streets_like_kitti_not_like_a_car_park():
    """Labelled cars per frame: KITTI's 7,481 training frames have 3.8; version 3 of the generator had 10.9."""
    cars = [sum(o.type == "Car" for o in generate_frame(seed)[1]) for seed in range(500, 530)]
    assert 3.0 <= np.mean(cars) <= 9.0 and min(cars) < 4


def test_augmentation_moves_points_and_boxes_together(kitti_dir):
    sample = KittiDataset(kitti_dir, ["000008"])[0]
    moved = augment(sample, np.random.default_rng(0))
    for before, after in zip(sample.gt_boxes, moved.gt_boxes):
        assert points_in_box(moved.points, after) == points_in_box(sample.points, before)


def box(x, y, l=3.9, w=1.6, yaw=0.0):
    return np.array([x, y, -1.0, l, w, 1.56, yaw])


def test_target_assignment_hand_made():
    anchors = np.stack([box(0, 0), box(0, 0, yaw=math.pi / 2), box(0.5, 0), box(10, 0), box(30, 0), box(0, 0.5)])
    gt = np.stack([box(0, 0)])
    ignore = np.stack([box(30, 0.2)])
    targets = assign_targets(anchors, gt, np.array([0]), ignore)
    # IoU with the gt: 1, 1.6^2 / (2 * 6.24 - 2.56) = 0.258, 3.4 / 4.4 = 0.773, 0, 0 (on the ignored box),
    # 4.29 / 8.19 = 0.524 (between 0.45 and 0.6: ignored)
    assert targets.labels.tolist() == [0, -1, 0, -1, -2, -2]
    assert targets.matched.tolist() == [0, -1, 0, -1, -1, -1]
    # A box that no anchor reaches 0.6 with still claims its best anchor.
    lonely = assign_targets(anchors[3:4], np.stack([box(10.6, 0.4)]), np.array([0]), np.zeros((0, 7)))
    assert lonely.labels.tolist() == [0]
    assert direction_targets(np.array([0.0, 1.0, math.pi, -2.0]), 2, 0.78539).tolist() == [1, 0, 0, 1]


def test_losses_hand_computed():
    p = torch.tensor([[0.9], [0.2]])
    t = torch.tensor([[1.0], [0.0]])
    expected = 0.25 * 0.1 ** 2 * -math.log(0.9) + 0.75 * 0.2 ** 2 * -math.log(0.8)
    assert focal_loss(p, t, torch.ones(2)).item() == pytest.approx(expected, rel=1e-5)
    assert focal_loss(p, t, torch.tensor([1.0, 0.0])).item() == pytest.approx(0.25 * 0.01 * -math.log(0.9), rel=1e-5)
    beta = 1 / 9
    assert smooth_l1(torch.tensor([0.05, -0.5])).tolist() == pytest.approx([0.5 * 0.05 ** 2 / beta, 0.5 - beta / 2])
    pred, target = torch.zeros(1, 7), torch.zeros(1, 7)
    pred[0, 6], target[0, 6] = 0.3, 0.3 + math.pi  # a half-turn apart: the sine difference does not see it
    a, b = sine_difference(pred, target)
    assert (a - b).abs().max().item() < 1e-6
    assert iou_loss(torch.tensor([0.2]), torch.tensor([0.6])).item() == pytest.approx(0.0)
    assert iou_loss(torch.tensor([0.0]), torch.tensor([1.0])).item() == pytest.approx(1.0 - beta / 2)


def test_tiny_training_loss_falls(tmp_path):
    from tadp.models.training.train import TrainConfig, train

    write_dataset(tmp_path / "data", 4, seed=11, progress=False)
    # bf16 (the default on CPUs with native bf16) must learn too, here on any CPU; no pasted objects, so the
    # frames it learns are the frames it is scored on.
    config = TrainConfig(epochs=12, batch_size=2, lr=0.003, seed=0, threads=2, gt_sampling_target=0,
                         precision="bf16")
    logs = []
    last = train("tiny", tmp_path / "data", tmp_path / "run", config, progress=False, log=logs.append)
    import json

    state = json.loads(last.with_suffix(".json").read_text())
    assert state["epoch"] == 12 and state["step"] == 24
    # Resume picks up the optimizer and step count.
    config.epochs = 13
    train("tiny", tmp_path / "data", tmp_path / "run", config, resume=True, progress=False, log=logs.append)
    assert any("resumed" in line for line in logs)
    resumed = json.loads(last.with_suffix(".json").read_text())
    assert resumed["step"] == 26
    # Each part of the run names the data it trained on, so a log that spans a data change says so.
    source = f"tadp synth generator version {SYNTH_VERSION}, seed 11, frames 4"
    assert resumed["data_source"] == source and resumed["configs"][-1]["data_source"] == source
    assert resumed["configs"][-1]["from_step"] == 24
    # The loss falls: compare the first and last recorded losses on the same frames, eval mode.
    from tadp.models import build_model
    from tadp.models.training.dataset import KittiDataset
    from tadp.models.training.train import compute_losses

    dataset = KittiDataset(tmp_path / "data")
    samples = [dataset[i] for i in range(len(dataset))]

    def loss_of(model):
        with torch.no_grad():
            maps = model([torch.from_numpy(s.points) for s in samples])
        return compute_losses(model, maps, samples, config.weights)["total"].item()

    assert loss_of(build_model("tiny", last)) < 0.85 * loss_of(build_model("tiny", seed=0))


@pytest.mark.parametrize("amx, avx512_bf16, expected", [(True, False, "bf16"), (False, True, "bf16"),
                                                       (False, False, "f32")])
def test_auto_precision_is_bf16_only_where_the_cpu_multiplies_bf16(monkeypatch, amx, avx512_bf16, expected):
    """Emulated bf16 is ~5x slower than fp32 (12.2 against 2.4 s per step on an AVX2 CPU), so ``auto``, the
    default, picks bf16 only with AMX or AVX-512 BF16; the config then holds what runs, which the log records."""
    from dataclasses import asdict

    from tadp.models.training.train import TrainConfig, resolve_precision

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    assert resolve_precision("auto") == expected
    assert TrainConfig().precision == expected and asdict(TrainConfig())["precision"] == expected
    assert TrainConfig(precision="f32").precision == "f32" and TrainConfig(precision="bf16").precision == "bf16"
    assert TrainConfig(precision="fp32").precision == "f32"  # the old spelling is still read
    with pytest.raises(ValueError, match="precision must be 'auto' or one of"):
        TrainConfig(precision="fp16")


def _synthetic_batch(tmp_path, frames=2):
    from tadp.models.training.dataset import KittiDataset

    write_dataset(tmp_path / "batch", frames, seed=5, progress=False)
    dataset = KittiDataset(tmp_path / "batch")
    return [dataset[i] for i in range(frames)]


def test_bf16_training_forward_is_finite_and_close_to_fp32(tmp_path):
    """The shipped preset under bf16 autocast (channels-last 2-D part): float32 head maps, finite losses within
    a few per cent of the fp32 losses from the same weights on the same batch, and finite gradients.

    The comparison uses the shipped weights, where resumed training runs: at a random initialisation the
    logits sit near ties and a batch of 8 positives puts bf16's direction loss 7-28 % from fp32's (the
    from-scratch loss curves are compared by `tadp bench-train`); there only finiteness is checked."""
    from tadp.models import build_model
    from tadp.models.training.losses import LossWeights
    from tadp.models.training.train import dense_channels_last, compute_losses

    checkpoint = Path(__file__).resolve().parents[1] / "checkpoints" / "tadp_lite_kitti_car.safetensors"
    samples = _synthetic_batch(tmp_path)
    clouds = [torch.from_numpy(s.points) for s in samples]
    weights = LossWeights()
    for model, compared in ((build_model("tadp_lite_kitti_car", checkpoint), True),
                            (build_model("tadp_lite_kitti_car", seed=0), False)):
        model.train()
        reference = compute_losses(model, model(clouds), samples, weights)
        dense_channels_last(model)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            maps = model(clouds, memory_format=torch.channels_last)
        assert all(t.dtype == torch.float32 for t in (maps.cls_probs, maps.box, maps.dir, maps.iou))
        losses = compute_losses(model, maps, samples, weights)
        for key in ("cls", "box", "dir", "iou", "giou", "total"):
            assert torch.isfinite(losses[key]), key
            if compared:
                assert abs(losses[key].item() - reference[key].item()) <= 0.05 * abs(reference[key].item()) + 1e-3, key
        losses["total"].backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_resumed_training_takes_the_steps_an_uninterrupted_run_takes(tmp_path):
    """Stopped after one step (mid-epoch) and resumed to three, the weights equal a straight three-step run:
    the optimizer moments, the position in the epoch and each batch's augmentation are restored."""
    write_dataset(tmp_path / "data", 8, seed=3, progress=False)
    _assert_resumed_equals_straight(tmp_path, dict(epochs=2, batch_size=2, threads=1, precision="f32",
                                                   gt_sampling_target=4))


def _assert_resumed_equals_straight(tmp_path, base: dict) -> Path:
    """Train ``tmp_path / "data"`` three steps straight, and one step then resumed to three: equal weights, bit
    for bit. Returns the straight run's checkpoint."""
    from safetensors.torch import load_file

    from tadp.models.training.train import TrainConfig, train

    straight = train("tiny", tmp_path / "data", tmp_path / "straight", TrainConfig(max_steps=3, **base),
                     progress=False, log=lambda *_: None)
    train("tiny", tmp_path / "data", tmp_path / "split", TrainConfig(max_steps=1, **base), progress=False,
          log=lambda *_: None)
    split = train("tiny", tmp_path / "data", tmp_path / "split", TrainConfig(max_steps=3, **base), resume=True,
                  progress=False, log=lambda *_: None)
    a, b = load_file(str(straight)), load_file(str(split))
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    return straight


def test_real_scans_replace_backgrounds_and_lend_their_objects(tmp_path):
    """With real scans: ``real_share`` of the samples are those scans (their own labels kept), every sample gets
    the bank's objects, the weights start from ``init`` (recorded by hash), and a resumed run still equals a
    straight one."""
    import hashlib
    import json

    from safetensors.torch import save_file

    from tadp.models import build_model
    from tadp.models.training.object_bank import PasteConfig
    from tadp.models.training.train import RealScans, TrainConfig, training_sample

    write_dataset(tmp_path / "data", 4, seed=3, progress=False)
    write_dataset(tmp_path / "real", 3, seed=900, progress=False)  # stands in for real labelled scans
    init = tmp_path / "init.safetensors"
    save_file({k: v.contiguous() for k, v in build_model("tiny", seed=7).state_dict().items()}, str(init))
    bank = PasteConfig(cars=2, negatives=0)
    base = dict(epochs=2, batch_size=2, threads=1, precision="f32", gt_sampling_target=4,
                real_data=str(tmp_path / "real"), real_frames=("000000", "000001"), real_share=0.5, bank=bank,
                init=str(init))
    config = TrainConfig(**base)
    real = RealScans.from_config(config)
    assert real.frames.frames == ["000000", "000001"] and {o.frame for o in real.bank.objects} <= {"000000", "000001"}
    dataset = KittiDataset(tmp_path / "data")
    always = TrainConfig(**{**base, "real_share": 1.0})
    drawn = [training_sample(dataset[0], None, always, np.random.default_rng(i), real).frame for i in range(6)]
    assert set(drawn) <= {"000000", "000001"}
    never = TrainConfig(**{**base, "real_share": 0.0})
    pasted = training_sample(dataset[0], None, never, np.random.default_rng(0), real)
    assert pasted.frame == dataset[0].frame and len(pasted.gt_boxes) > len(dataset[0].gt_boxes)

    straight = _assert_resumed_equals_straight(tmp_path, base)
    state = json.loads(straight.with_suffix(".json").read_text())
    assert state["init_sha256"] == hashlib.sha256(init.read_bytes()).hexdigest()
    assert state["config"]["real_share"] == 0.5 and state["config"]["bank"]["cars"] == 2
