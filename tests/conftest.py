"""Shared fixtures: the real KITTI frames (``TADP_KITTI_DIR``) and the shipped model exported once per test run.
Helpers that tests import live in ``support.py``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

KITTI_ENV = "TADP_KITTI_DIR"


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


@pytest.fixture(scope="session")
def adapt_dir(kitti_dir) -> Path:
    """The real labelled adaptation frames (``TADP_ADAPT_DIR``, else ``kitti_adapt`` beside the test frames)."""
    path = Path(os.environ.get("TADP_ADAPT_DIR") or kitti_dir.parent / "kitti_adapt")
    if not (path / "velodyne").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"no adaptation frames at {path} in CI; the tests that read them must run there")
        pytest.skip(f"real adaptation frames not available at {path}: set TADP_ADAPT_DIR")
    return path


@pytest.fixture(scope="session")
def shipped_onnx(tmp_path_factory, worker_id):
    """The default preset exported once per test run, with the shipped checkpoint when it is in the checkout.

    Under pytest-xdist every worker asks for it; the first exports it into the run's shared temporary folder and
    the others wait on the lock and read the same file (pytest-xdist's recipe for a session fixture built once)."""
    from filelock import FileLock

    from tadp.export.onnx_export import export_onnx
    from tadp.models import build_model

    root = Path(__file__).resolve().parents[1]
    checkpoint = root / "checkpoints" / "tadp_lite_kitti_car.safetensors"
    checkpoint = checkpoint if checkpoint.exists() else None
    shared = tmp_path_factory.getbasetemp() if worker_id == "master" else tmp_path_factory.getbasetemp().parent
    path = shared / "shipped" / "tadp_lite_kitti_car.onnx"
    with FileLock(str(shared / "shipped.lock")):
        if not path.exists():
            rng = np.random.default_rng(0)
            points = rng.uniform([0, -40, -3, 0], [70, 40, 1, 1], (20000, 4)).astype(np.float32)
            # Written under another name and renamed last, so a file at ``path`` is always a whole export.
            partial = path.with_name("partial.onnx")
            # The unsimplified copy beside it is what the benchmark profiles (tests/test_export.py holds them equal).
            export_onnx(build_model("tadp_lite_kitti_car", checkpoint), partial, points, checkpoint=checkpoint,
                        unsimplified_copy=path.with_suffix(".unsimplified.onnx"))
            partial.rename(path)
    return path, checkpoint


def pytest_terminal_summary(terminalreporter):
    from support import FUZZ_REPORT

    if FUZZ_REPORT:
        terminalreporter.section("fuzzing (hypothesis examples per case, by outcome)")
        for case, counts in FUZZ_REPORT.items():
            outcomes = ", ".join(f"{v} {k}" for k, v in counts.items())
            terminalreporter.write_line(f"{case}: {sum(counts.values())} examples ({outcomes})")
