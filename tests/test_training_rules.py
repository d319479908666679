"""The paper's training rules: the GIoU loss of Eq. 4, the total loss of Eq. 4 with its weights, the IoU target
in 3-D, objects outside easy / moderate / hard not learned, and points shuffled before the training voxel cap."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from tadp.core.geometry import iou_3d_pairs
from tadp.core.kitti import difficulty, read_labels
from tadp.models import build_model, preset
from tadp.models.box_coder import encode_boxes
from tadp.models.heads import HeadMaps
from tadp.models.training.dataset import KittiDataset, Sample, augment
from tadp.models.training.giou import giou_3d, giou_loss
from tadp.models.training.losses import LossWeights, smooth_l1
from tadp.models.training.train import compute_losses


def boxes(*rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


# --- GIoU (Eq. 4) -------------------------------------------------------------------------------------------

def test_identical_boxes_give_zero_loss():
    a = boxes([1.0, 2.0, -1.0, 3.9, 1.6, 1.5, 0.3], [0, 0, 0, 1, 2, 3, -2.0])
    iou, giou = giou_3d(a, a.clone())
    assert torch.allclose(iou, torch.ones(2, dtype=iou.dtype)) and torch.allclose(giou, torch.ones(2, dtype=iou.dtype))
    assert giou_loss(a, a.clone(), smooth_l1).item() == pytest.approx(0.0, abs=1e-12)


def test_disjoint_boxes_give_the_enclosing_box_term():
    # Unit cubes 3 m apart along x: IoU 0, union 2, enclosing box 4 x 1 x 1 = 4 -> GIoU = 0 - (4 - 2) / 4.
    a, b = boxes([0, 0, 0, 1, 1, 1, 0]), boxes([3, 0, 0, 1, 1, 1, 0])
    iou, giou = giou_3d(a, b)
    assert iou.item() == 0 and giou.item() == pytest.approx(-0.5)
    beta = 1 / 9
    assert giou_loss(a, b, smooth_l1).item() == pytest.approx(1.5 - 0.5 * beta)
    # Stacked vertically with a 1 m gap: enclosing 1 x 1 x 3.
    iou, giou = giou_3d(a, boxes([0, 0, 2, 1, 1, 1, 0]))
    assert giou.item() == pytest.approx(0 - (3 - 2) / 3)
    # A 45-degree box: its corners reach +-sqrt(2) / 2; enclosing x from -0.5 to 3 + 0.707, y +-0.707.
    iou, giou = giou_3d(a, boxes([3, 0, 0, 1, 1, 1, math.pi / 4]))
    half = math.sqrt(2) / 2
    enclosing = (3 + half + 0.5) * (2 * half) * 1
    assert giou.item() == pytest.approx(-(enclosing - 2) / enclosing)


def test_rotated_overlaps_against_monte_carlo_and_the_exact_numpy_iou():
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-1, 1, (12, 3)), rng.uniform(1, 4, (12, 3)), rng.uniform(-3, 3, (12, 1))], 1)
    b = a + np.concatenate([rng.normal(0, 0.7, (12, 3)), rng.normal(0, 0.3, (12, 3)).clip(-0.5),
                            rng.normal(0, 0.8, (12, 1))], 1)
    iou, _ = giou_3d(torch.from_numpy(a), torch.from_numpy(b))
    np.testing.assert_allclose(iou.numpy(), iou_3d_pairs(a, b), atol=1e-9)

    def inside(points, box):
        d = points - box[:3]
        c, s = math.cos(box[6]), math.sin(box[6])
        u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        return (abs(u) <= box[3] / 2) & (abs(v) <= box[4] / 2) & (abs(d[:, 2]) <= box[5] / 2)

    for i in range(len(a)):
        low = np.minimum(a[i, :3], b[i, :3]) - 3
        high = np.maximum(a[i, :3], b[i, :3]) + 3
        points = rng.uniform(low, high, (200_000, 3))
        in_a, in_b = inside(points, a[i]), inside(points, b[i])
        estimate = (in_a & in_b).sum() / max((in_a | in_b).sum(), 1)
        assert iou[i].item() == pytest.approx(estimate, abs=0.01)


@pytest.mark.parametrize("case", ["touching", "nested", "identical", "crossed", "corner on edge"])
def test_gradients_are_finite(case):
    pairs = {
        "touching": ([0, 0, 0, 1, 1, 1, 0], [1, 0, 0, 1, 1, 1, 0]),
        "nested": ([0, 0, 0, 4, 4, 4, 0.3], [0.2, 0.1, 0, 1, 1, 1, 1.0]),
        "identical": ([1, 1, 1, 2, 1, 1, 0.5], [1, 1, 1, 2, 1, 1, 0.5]),
        "crossed": ([0, 0, 0, 4, 1, 1, 0], [0, 0, 0, 4, 1, 1, math.pi / 2]),
        "corner on edge": ([0, 0, 0, 2, 2, 1, 0], [1 + math.sqrt(2) / 2, 0, 0, 1, 1, 1, math.pi / 4]),
    }
    a, b = (torch.tensor([p], dtype=torch.float64, requires_grad=True) for p in pairs[case])
    giou_loss(a, b, smooth_l1).backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    assert a.grad.abs().sum() > 0 or case == "identical"


# --- the total loss of Eq. 4 and the IoU target ---------------------------------------------------------------

@pytest.fixture(scope="module")
def one_car_batch():
    model = build_model("tiny").train()
    gt = np.array([[20.0, 2.0, -1.0, 3.9, 1.6, 1.56, 0.1]], np.float32)
    sample = Sample("x", np.zeros((0, 4), np.float32), gt, np.zeros(1, np.int64), np.zeros((0, 7), np.float32))
    height, width = model.config.bev_shape
    per_location = model.anchors.shape[0] // (height * width)
    rng = np.random.default_rng(1)
    maps = HeadMaps(torch.from_numpy(rng.uniform(0.01, 0.99, (1, per_location, height, width))).float(),
                    torch.from_numpy(rng.normal(0, 0.2, (1, per_location * 7, height, width))).float(),
                    torch.from_numpy(rng.normal(0, 1, (1, per_location * 2, height, width))).float(),
                    torch.from_numpy(rng.uniform(-1, 1, (1, per_location, height, width))).float())
    return model, maps, sample


def test_total_is_eq4_with_the_papers_weights(one_car_batch):
    model, maps, sample = one_car_batch
    terms = compute_losses(model, maps, [sample], LossWeights())
    assert terms["positives"] > 0 and all(terms[k].item() > 0 for k in ("cls", "box", "dir", "iou", "giou"))
    expected = (1 * terms["cls"] + 1 * (terms["iou"] + terms["giou"]) + 2 * terms["box"] + 0.2 * terms["dir"])
    assert terms["total"].item() == pytest.approx(expected.item(), rel=1e-6)
    without = compute_losses(model, maps, [sample], LossWeights(), giou=False)
    assert without["giou"].item() == 0 and without["total"].item() == pytest.approx(
        (expected - terms["giou"]).item(), rel=1e-6)


def test_the_iou_target_is_the_3d_iou_of_the_decoded_box(one_car_batch):
    model, maps, sample = one_car_batch
    terms = compute_losses(model, maps, [sample], LossWeights())
    # Recompute the IoU term by hand for the positive anchors: decoded box vs ground truth, IoU in 3-D.
    from tadp.models.box_coder import decode_boxes
    from tadp.models.training.targets import assign_targets

    anchors = model.anchors.numpy().astype(np.float64)
    first = model.config.anchors[0]
    targets = assign_targets(anchors, sample.gt_boxes, sample.gt_labels, sample.ignore_boxes,
                             first.matched_threshold, first.unmatched_threshold)
    index = np.nonzero(targets.positive)[0]
    count = anchors.shape[0]
    pred = maps.box[0].permute(1, 2, 0).reshape(count, 7)[index]
    decoded = decode_boxes(pred, model.anchors[index]).detach().numpy().astype(np.float64)
    gt = sample.gt_boxes[targets.matched[targets.positive]].astype(np.float64)
    target = iou_3d_pairs(decoded, gt)
    predicted = maps.iou[0].permute(1, 2, 0).reshape(count, 1)[index, 0].double().numpy()
    x = np.abs(predicted - (2 * target - 1))
    beta = 1 / 9
    by_hand = np.where(x < beta, 0.5 * x ** 2 / beta, x - 0.5 * beta).sum() / len(index)
    assert terms["iou"].item() == pytest.approx(by_hand, rel=1e-5)
    giou = giou_3d(torch.from_numpy(decoded), torch.from_numpy(gt))[1].numpy()
    x = np.abs(1 - giou)
    assert terms["giou"].item() == pytest.approx(np.where(x < beta, 0.5 * x ** 2 / beta, x - 0.5 * beta).sum()
                                                 / len(index), rel=1e-5)
    # The box target is the residual of the ground truth against the anchor.
    assert torch.allclose(encode_boxes(decode_boxes(pred, model.anchors[index]), model.anchors[index]), pred,
                          atol=1e-5)


# --- data rules -----------------------------------------------------------------------------------------------

def test_objects_outside_easy_moderate_hard_are_not_learned(kitti_dir):
    levels = [difficulty(o) for o in read_labels(kitti_dir / "label_2" / "000008.txt") if o.type == "Car"]
    rated = KittiDataset(kitti_dir, ["000008"])[0]
    every = KittiDataset(kitti_dir, ["000008"], rated_only=False)[0]
    assert len(every.gt_boxes) == len(levels) == 6
    assert len(rated.gt_boxes) == sum(level >= 0 for level in levels) == 4
    # The two unrated cars are ignored (neither positive nor background), not dropped into the background.
    assert len(rated.ignore_boxes) == len(every.ignore_boxes) + 2


def test_points_are_shuffled_before_the_training_voxel_cap():
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([0, -20, -2, 0], [25, 0, 0, 1], (4000, 4)),
                             rng.uniform([25, 0, -2, 0], [50, 20, 0, 1], (4000, 4))]).astype(np.float32)
    sample = Sample("x", points, np.zeros((0, 7), np.float32), np.zeros(0, np.int64), np.zeros((0, 7), np.float32))
    kept = augment(sample, np.random.default_rng(1), rotation=0, scale=(1, 1), flip=False, shuffle=False)
    shuffled = augment(sample, np.random.default_rng(1), rotation=0, scale=(1, 1), flip=False)
    np.testing.assert_array_equal(kept.points, points)
    assert not np.array_equal(shuffled.points, points)
    np.testing.assert_array_equal(np.sort(shuffled.points, axis=0), np.sort(points, axis=0))  # a permutation
    # The voxel cap now samples the whole frame: with room for half of the voxels, both halves of the scan
    # order (near-left, then far-right) keep voxels.
    config = preset("tiny")
    model = build_model(dataclasses.replace(config, voxel=dataclasses.replace(config.voxel, max_voxels_train=2000)))
    model.train()
    for cloud, both in ((kept.points, False), (shuffled.points, True)):
        features, _ = model.voxelize(torch.from_numpy(cloud))
        assert len(features) == 2000
        far = (features[:, 0] > 25).sum().item()
        assert (far > 500) == both, far
