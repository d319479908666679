"""Which cell a point lands in, on and next to every cell boundary of each axis, against a per-point reference.

The reference is spconv's rule written out in numpy: ``floor(float32(float32(p - low) / size))``, a point kept
when ``low <= p < high``. Points sit on the float32 nearest to each nominal boundary ``low + k * size`` and up to
three float32 steps either side of it (steps of ``p - low``), where the rounding of the difference and of the
quotient decides the cell.

Each sweep runs through the PyTorch voxelizer and through the voxelizer exported alone to ONNX, on onnxruntime
and on OpenVINO (which divides by multiplying with the reciprocal, so its quotient alone puts boundary points a
cell off: the comparison against the exact thresholds puts them back)."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from tadp.models.config import VoxelConfig
from tadp.models.voxelizer import Voxelizer
from support import needs_openvino

ULPS = 3
# The paper's KITTI grid and the pillar-like grid of the small preset (another size and origin).
CONFIGS = {"kitti": VoxelConfig(),
           "coarse": VoxelConfig(point_range=(0.0, -25.6, -3.0, 51.2, 25.6, 1.0), voxel_size=(0.2, 0.2, 0.1))}


def reference_cells(points: np.ndarray, config: VoxelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per point: kept (bool ``[N]``) and its cell ``(z, y, x)`` (``[N, 3]`` int64), by spconv's float32 rule."""
    low = np.array(config.point_range[:3], np.float32)
    high = np.array(config.point_range[3:], np.float32)
    size = np.array(config.voxel_size, np.float32)
    xyz = points[:, :3].astype(np.float32)
    kept = np.all((xyz >= low) & (xyz < high), axis=1)
    cell = np.floor((xyz - low) / size).astype(np.int64)  # float32 throughout, as spconv computes it
    return kept, cell[:, ::-1]


def boundary_sweep(config: VoxelConfig, axis: int) -> np.ndarray:
    """Points ``[N, 4]`` float32 on and around every boundary of ``axis``; the other two coordinates at cell
    centres chosen so that no two points share a voxel (each voxel then holds one point, and the voxelizer's
    coords list the kept points' cells in input order)."""
    low, size = config.point_range[axis], config.voxel_size[axis]
    cells = config.grid_size[axis]
    nominal = (low + np.arange(cells + 1) * size).astype(np.float32)
    # One step is a float32 step of p or of p - low, whichever is coarser: near p = 0 the point's own steps are
    # far finer than those of the difference that decides its cell.
    step = np.spacing(np.maximum(np.abs(nominal), np.float32(abs(low) + abs(nominal).max()))).astype(np.float32)
    around = [nominal]
    for k in range(1, ULPS + 1):
        around += [nominal + np.float32(k) * step, nominal - np.float32(k) * step]
    along = np.stack(around, axis=1).reshape(-1)  # boundary by boundary
    others = [a for a in range(3) if a != axis]
    first, second = (config.grid_size[a] for a in others)
    index = np.arange(len(along))
    assert len(along) <= first * second, "the sweep needs one voxel per point"
    points = np.zeros((len(along), 4), np.float32)
    points[:, axis] = along
    for a, cell in zip(others, (index % first, index // first)):
        points[:, a] = config.point_range[a] + (cell + 0.5) * config.voxel_size[a]
    points[:, 3] = np.linspace(0, 1, len(along), dtype=np.float32)
    return points


def expected(points: np.ndarray, config: VoxelConfig) -> np.ndarray:
    kept, cells = reference_cells(points, config)
    return cells[kept]


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def exported(request, tmp_path_factory):
    """The voxelizer alone, exported (dynamo, opset 18) with a dynamic point count."""
    config = CONFIGS[request.param]
    module = Voxelizer(config).eval()
    path = tmp_path_factory.mktemp("voxel_cells") / f"voxelizer_{request.param}.onnx"
    example = torch.from_numpy(boundary_sweep(config, 2))
    torch.onnx.export(module, (example,), str(path), dynamo=True, opset_version=18, input_names=["points"],
                      output_names=["features", "coords"],
                      dynamic_shapes=({0: torch.export.Dim("num_points", min=2)},), verbose=False)
    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    return config, module, path


def test_reference_puts_points_on_both_sides_of_every_boundary():
    """The fixture is what it claims: around each boundary the reference cells differ by one, and rounding of
    ``p - low`` puts some points a cell away from their exact decimal cell (the cases a division alone gets
    wrong)."""
    config = CONFIGS["kitti"]
    for axis in range(3):
        points = boundary_sweep(config, axis)
        kept, cells = reference_cells(points, config)
        per_boundary = cells[:, 2 - axis].reshape(config.grid_size[axis] + 1, 2 * ULPS + 1)
        inner = per_boundary[1:-1]
        assert (inner.max(axis=1) - inner.min(axis=1) == 1).all()  # both cells present at every inner boundary
        assert kept.sum() < len(points)  # the upper edge and below the lower edge are dropped
        exact = np.floor((points[:, axis].astype(np.float64) - config.point_range[axis])
                         / config.voxel_size[axis] + 1e-12)
        assert (cells[:, 2 - axis] != exact).any()  # float32 rounding moves some points across


@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_pytorch_voxelizer_on_every_boundary(exported, axis):
    config, module, _ = exported
    points = boundary_sweep(config, axis)
    with torch.no_grad():
        _, coords = module(torch.from_numpy(points))
    np.testing.assert_array_equal(coords.numpy(), expected(points, config))


@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_onnxruntime_voxelizer_on_every_boundary(exported, axis):
    config, _, path = exported
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    points = boundary_sweep(config, axis)
    features, coords = session.run(None, {"points": points})
    np.testing.assert_array_equal(coords, expected(points, config))
    kept, _ = reference_cells(points, config)
    np.testing.assert_array_equal(features, points[kept])  # one point per voxel: the mean is the point


@needs_openvino
@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_openvino_voxelizer_on_every_boundary(exported, axis):
    import openvino as ov

    from tadp.runtime.openvino_backend import lookups_as_gather

    config, _, path = exported
    core = ov.Core()
    model = core.read_model(str(path))
    lookups_as_gather(model)  # as the OpenVINO backend runs the file
    compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    points = boundary_sweep(config, axis)
    features, coords = (np.asarray(t) for t in compiled.create_infer_request().infer({"points": points}).to_tuple())
    np.testing.assert_array_equal(coords, expected(points, config))


@pytest.mark.parametrize("error", [-2e-6, 2e-6], ids=["quotient-high", "quotient-low"])
@pytest.mark.parametrize("axis", [0, 1, 2], ids=["x", "y", "z"])
def test_cells_are_right_whichever_way_the_quotient_errs(axis, error):
    """A runtime's quotient may land a cell high (OpenVINO's reciprocal does here) or a cell low: the divisor
    the guess uses is put off by ``error`` (relative), the threshold tables stay exact, and every point still
    gets the reference cell, while the guess alone misplaces some."""
    config = CONFIGS["kitti"]
    module = Voxelizer(config).eval()
    module.size.mul_(1 + error)
    points = boundary_sweep(config, axis)
    kept, cells = reference_cells(points, config)
    low = np.float32(config.point_range[axis])
    guess = np.floor((points[kept, axis] - low) / module.size[axis].numpy())
    off = cells[kept, 2 - axis] - guess  # +1: the guess is a cell low
    assert (off != 0).sum() > 50 and set(np.unique(off)) == {0, 1 if error > 0 else -1}
    with torch.no_grad():
        _, coords = module(torch.from_numpy(points))
    np.testing.assert_array_equal(coords.numpy(), cells[kept])
