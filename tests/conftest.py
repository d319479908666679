"""Shared fixtures: the real KITTI frames (``TADP_KITTI_DIR``) and voxel coordinates made from them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

KITTI_ENV = "TADP_KITTI_DIR"
FRAMES = ("000000", "000001", "000002", "000003", "000004", "000005", "000008")
# KITTI car range and voxel size (x, y, z), giving the 1408 x 1600 x 40 grid.
POINT_RANGE = np.array([0.0, -40.0, -3.0, 70.4, 40.0, 1.0])
VOXEL_SIZE = np.array([0.05, 0.05, 0.1])


def _kitti_dir() -> Path | None:
    value = os.environ.get(KITTI_ENV)
    if not value:
        return None
    path = Path(value)
    if not (path / "velodyne").is_dir():
        # Set but wrong is a broken setup, not a reason to skip: CI must run these tests.
        raise pytest.UsageError(f"{KITTI_ENV}={value} has no velodyne/ folder")
    return path


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    path = _kitti_dir()
    if path is None:
        if os.environ.get("CI"):
            pytest.fail(f"{KITTI_ENV} is not set in CI; the real-frame tests must run there")
        pytest.skip(f"real KITTI frames not available: set {KITTI_ENV} to a folder with velodyne/ label_2/ calib/")
    return path


def load_frame(kitti_dir: Path, frame: str) -> np.ndarray:
    """Points ``[N, 4]`` float32 (x, y, z, reflectance) of one KITTI velodyne file."""
    return np.fromfile(kitti_dir / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)


def voxel_indices(points: np.ndarray, batch: int = 0) -> np.ndarray:
    """Unique voxel sites ``[V, 4]`` int32 (batch, z, y, x) of the points inside the KITTI car range.

    A plain numpy reference, independent of the project's voxelizer."""
    cell = np.floor((points[:, :3] - POINT_RANGE[:3]) / VOXEL_SIZE).astype(np.int64)
    grid = np.round((POINT_RANGE[3:] - POINT_RANGE[:3]) / VOXEL_SIZE).astype(np.int64)
    inside = ((cell >= 0) & (cell < grid)).all(axis=1)
    xyz = np.unique(cell[inside], axis=0)
    zyx = xyz[:, ::-1]
    return np.concatenate([np.full((len(zyx), 1), batch), zyx], axis=1).astype(np.int32)


@pytest.fixture(scope="session")
def shipped_onnx(tmp_path_factory):
    """The default preset exported once per session, with the shipped checkpoint when it is in the checkout."""
    from tadp.export.onnx_export import export_onnx
    from tadp.models import build_model

    root = Path(__file__).resolve().parents[1]
    checkpoint = root / "checkpoints" / "tadp_lite_kitti_car.safetensors"
    checkpoint = checkpoint if checkpoint.exists() else None
    rng = np.random.default_rng(0)
    points = rng.uniform([0, -40, -3, 0], [70, 40, 1, 1], (20000, 4)).astype(np.float32)
    path = tmp_path_factory.mktemp("shipped") / "tadp_lite_kitti_car.onnx"
    export_onnx(build_model("tadp_lite_kitti_car", checkpoint), path, points, checkpoint=checkpoint)
    return path, checkpoint
