"""Test helpers shared by several modules: the real KITTI frames and the paper's voxel grid, stated once.

The grid is written from the paper (0.05 x 0.05 x 0.1 m voxels over [0, 70.4] x [-40, 40] x [-3, 1] m, a
1408 x 1600 x 40 grid), not read from the presets, so a preset that drifts from the paper fails a test."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tadp.bench.service_load import free_port  # noqa: F401 (the tests' free port)
from tadp.core.cloud_formats import read_cloud
from tadp.runtime.openvino_backend import openvino_available

needs_openvino = pytest.mark.skipif(not openvino_available(),
                                    reason="OpenVINO is not installed (pip install 'tadp[openvino]'; CI installs it)")

FRAMES = ("000000", "000001", "000002", "000003", "000004", "000005", "000008")
# KITTI car range and voxel size (x, y, z), giving the 1408 x 1600 x 40 grid.
POINT_RANGE = np.array([0.0, -40.0, -3.0, 70.4, 40.0, 1.0])
VOXEL_SIZE = np.array([0.05, 0.05, 0.1])
KITTI_SHAPE = [41, 1600, 1408]  # (D, H, W) of VoxelBackBone8x's input: 40 z-cells plus one


# Fuzz tests record "case -> Counter(decoded=..., refused=...)" here; conftest prints it in the summary.
FUZZ_REPORT: dict = {}


def load_frame(kitti_dir: Path, frame: str) -> np.ndarray:
    """Points ``[N, 4]`` float32 (x, y, z, reflectance) of one KITTI velodyne file."""
    return read_cloud(kitti_dir / "velodyne" / f"{frame}.bin")


def voxel_indices(points: np.ndarray, batch: int = 0) -> np.ndarray:
    """Unique voxel sites ``[V, 4]`` int32 (batch, z, y, x) of the points inside the KITTI car range.

    A plain numpy reference, independent of the project's voxelizer."""
    cell = np.floor((points[:, :3] - POINT_RANGE[:3]) / VOXEL_SIZE).astype(np.int64)
    grid = np.round((POINT_RANGE[3:] - POINT_RANGE[:3]) / VOXEL_SIZE).astype(np.int64)
    inside = ((cell >= 0) & (cell < grid)).all(axis=1)
    xyz = np.unique(cell[inside], axis=0)
    zyx = xyz[:, ::-1]
    return np.concatenate([np.full((len(zyx), 1), batch), zyx], axis=1).astype(np.int32)


@contextmanager
def running_server(model: str, arguments: tuple[str, ...] = (), **settings):
    """A real ``tadp serve`` process (:func:`tadp.bench.service_load.running_service`), one inference thread unless
    ``threads`` says otherwise: ``(base URL, process)``."""
    from tadp.bench.service_load import running_service

    with running_service(model, int(settings.pop("threads", 1)), arguments, **settings) as served:
        yield served


@contextmanager
def app_client(model, raise_server_exceptions: bool = True, **settings):
    """The app in process (FastAPI's TestClient, lifespan run: the model loaded and warmed up), one inference
    thread unless ``threads`` says otherwise."""
    from fastapi.testclient import TestClient

    from tadp.service.app import create_app
    from tadp.service.settings import Settings

    config = Settings(model_path=str(model), **{"threads": 1, **settings})
    with TestClient(create_app(config), raise_server_exceptions=raise_server_exceptions) as client:
        yield client
