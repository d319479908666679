"""The voxelizer against a per-point loop that implements its definition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tadp.models.config import VoxelConfig
from tadp.models.voxelizer import Voxelizer
from support import FRAMES, load_frame


def expected_fn(points: np.ndarray, config: VoxelConfig, max_voxels: int):
    """Walk the points in order: a voxel is born at its first point, keeps its first k points, and is dropped
    if born after the cap. Returns (features [V, 4] means, coords [V, 3] (z, y, x))."""
    low = np.array(config.point_range[:3], np.float32)
    high = np.array(config.point_range[3:], np.float32)
    size = np.array(config.voxel_size, np.float32)
    grid = np.array(config.grid_size)
    voxels: dict[tuple, list] = {}
    order: list[tuple] = []
    for p in points:
        if not (np.all(np.isfinite(p)) and np.all(p[:3] >= low) and np.all(p[:3] < high)):
            continue
        cell = tuple(np.minimum(((p[:3] - low) / size).astype(np.int64), grid - 1)[::-1])
        if cell not in voxels:
            if len(order) >= max_voxels:
                continue
            voxels[cell] = []
            order.append(cell)
        if len(voxels[cell]) < config.max_points_per_voxel:
            voxels[cell].append(p)
    features = np.array([np.sum(voxels[c], axis=0) / len(voxels[c]) for c in order], np.float32).reshape(-1, 4)
    return features, np.array(order, np.int64).reshape(-1, 3)


def check(points: np.ndarray, config: VoxelConfig, training: bool = False):
    voxelizer = Voxelizer(config).train(training)
    features, coords = voxelizer(torch.from_numpy(points))
    expected_features, expected_coords = expected_fn(points, config, voxelizer.max_voxels)
    assert coords.dtype == torch.int32
    np.testing.assert_array_equal(coords.numpy(), expected_coords)
    np.testing.assert_allclose(features.numpy(), expected_features, rtol=1e-6, atol=1e-6)
    return features, coords


@pytest.mark.parametrize("frame", FRAMES)
def test_real_frames(kitti_dir, frame):
    features, _ = check(load_frame(kitti_dir, frame), VoxelConfig())
    assert 10000 < len(features) <= 40000


def test_training_cap_keeps_the_first_born_voxels(kitti_dir):
    features, _ = check(load_frame(kitti_dir, "000001"), VoxelConfig(), training=True)
    assert len(features) == 16000


def test_overflowing_voxel_keeps_first_points_in_input_order():
    config = VoxelConfig()
    points = np.array([[1.001, 0.001, 0.001, r] for r in range(8)], np.float32)  # 8 points, one voxel
    features, coords = check(points, config)
    assert features[0, 3].item() == pytest.approx(np.mean(range(5)))


def test_duplicates_nan_inf_and_out_of_range():
    rng = np.random.default_rng(0)
    points = rng.uniform([0, -40, -3, 0], [70.4, 40, 1, 1], (500, 4)).astype(np.float32)
    points = np.concatenate([points, points[:50]])  # duplicate points
    points[10] = [np.nan, 0, 0, 0]
    points[11] = [1, np.inf, 0, 0]
    points[12] = [1, 1, 0, np.nan]
    points[13] = [1e30, 0, 0, 0]
    points[14] = [70.4, 0, 0, 0]  # the upper bound is exclusive
    points[15] = [0, -40, -3, 0.5]  # the lower bound is inclusive
    check(points, VoxelConfig())


@pytest.mark.parametrize("count", [0, 1])
def test_empty_and_single(count):
    points = np.array([[5.0, 1.0, -1.0, 0.3]], np.float32)[:count].reshape(-1, 4)
    features, coords = check(points, VoxelConfig())
    assert len(features) == count and coords.shape == (count, 3)


def test_all_out_of_range():
    features, _ = check(np.full((100, 4), -50.0, np.float32), VoxelConfig())
    assert len(features) == 0


def test_deterministic(kitti_dir):
    points = torch.from_numpy(load_frame(kitti_dir, "000008"))
    voxelizer = Voxelizer(VoxelConfig()).eval()
    a, b = voxelizer(points), voxelizer(points)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
