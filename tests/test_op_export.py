"""Each op alone through ``torch.onnx.export`` (dynamo, opset 18) with dynamic sizes, run in onnxruntime.

Exported with one input, validated on others (a later failure in the full model can then be localised)."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from tadp.models.ops import sparse as sp
from tadp.models.ops.lookup import sparse_nonzero
from tadp.models.ops.deform_conv import DeformConv2d
from tadp.runtime.openvino_backend import lookups_as_gather
from support import KITTI_SHAPE as SHAPE
from support import load_frame, needs_openvino, voxel_indices


def export(module, args, dynamic_shapes, path, input_names):
    torch.onnx.export(module, args, path, dynamo=True, dynamic_shapes=dynamic_shapes, input_names=input_names,
                      opset_version=18, verbose=False)
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    domains = {node.domain for node in model.graph.node}
    assert domains <= {"", "ai.onnx"}, f"non-standard operator domains {domains}"
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) == 18
    return ort.InferenceSession(path, providers=["CPUExecutionProvider"])


class SparseChain(torch.nn.Module):
    """A submanifold conv, a strided conv recording a key, and its inverse: every map kind once. ``max_sites``
    below 65,536 makes the first level's column table int16 (``index_maps.build_site_table``)."""

    def __init__(self, max_sites: int | None = None):
        super().__init__()
        self.max_sites = max_sites
        self.subm = sp.SubMConv3d(4, 8, 3, padding=1, indice_key="subm1")
        self.down = sp.SparseConv3d(8, 16, 3, stride=2, padding=1, indice_key="down1")
        self.up = sp.SparseInverseConv3d(16, 4, 3, indice_key="down1")

    def forward(self, features, indices):
        x = sp.SparseConvTensor(features, indices, SHAPE, 1, max_sites=self.max_sites)
        a = self.subm(x)
        b = self.down(a)
        c = self.up(b)
        return a.features, b.features, b.indices, c.features


@pytest.fixture(scope="module", params=[None, 65535], ids=["int32-column-ids", "int16-column-ids"])
def sparse_session(request, tmp_path_factory):
    torch.manual_seed(0)
    module = SparseChain(request.param).eval()
    rng = np.random.default_rng(0)
    indices = np.unique(np.concatenate([np.zeros((500, 1)), rng.integers(0, SHAPE, (500, 3))], 1), axis=0)
    indices = torch.from_numpy(indices.astype(np.int32))
    n = torch.export.Dim("num_voxels", min=0)
    path = str(tmp_path_factory.mktemp("onnx") / "sparse_chain.onnx")
    session = export(module, (torch.randn(len(indices), 4), indices), ({0: n}, {0: n}), path,
                     ["features", "indices"])
    return module, session, path


def check_sparse(module, session, indices: np.ndarray):
    features = np.random.default_rng(1).standard_normal((len(indices), 4)).astype(np.float32)
    with torch.no_grad():
        expected = module(torch.from_numpy(features), torch.from_numpy(indices))
    got = session.run(None, {"features": features, "indices": indices})
    np.testing.assert_array_equal(got[2], expected[2].numpy())  # integer sites: identical, same order
    for g, e in zip(got[:2] + got[3:], expected[:2] + expected[3:]):
        assert g.shape == tuple(e.shape)
        if g.size:
            assert np.abs(g - e.numpy()).max() <= 1e-4


@pytest.mark.parametrize("frame", ["000008", "000001"])
def test_sparse_maps_and_gemm_on_real_frames(sparse_session, kitti_dir, frame):
    check_sparse(*sparse_session[:2], voxel_indices(load_frame(kitti_dir, frame)))


@needs_openvino
def test_sparse_maps_are_the_same_in_openvino(sparse_session, kitti_dir):
    """The same file on OpenVINO's CPU plugin, as the OpenVINO runtime compiles it (lookups as Gather), on a full
    sweep: the strided conv's output sites identical, the features as close as onnxruntime's. OpenVINO divides
    int32 in float32: z masks shifted by divisions lost output sites on this sweep and failed here."""
    import openvino as ov

    _, session, path = sparse_session
    indices = voxel_indices(load_frame(kitti_dir, "000001"))
    assert len(indices) > 30000
    features = np.random.default_rng(1).standard_normal((len(indices), 4)).astype(np.float32)
    expected = session.run(None, {"features": features, "indices": indices})
    model = ov.Core().read_model(path)
    assert lookups_as_gather(model) > 0
    compiled = ov.Core().compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    result = compiled({"features": features, "indices": indices})
    got = [result[output] for output in compiled.outputs]
    np.testing.assert_array_equal(got[2], expected[2])
    for g, e in zip(got[:2] + got[3:], expected[:2] + expected[3:]):
        assert g.shape == e.shape and np.abs(g - e).max() <= 1e-4


@pytest.mark.parametrize("count", [0, 1, 2])
def test_sparse_on_tiny_inputs(sparse_session, count):
    indices = np.array([[0, 0, 0, 0], [0, 40, 1599, 1407]][:count], dtype=np.int32).reshape(-1, 4)
    check_sparse(*sparse_session[:2], indices)


class DenseView(torch.nn.Module):
    def forward(self, features, indices):
        dense = sp.SparseConvTensor(features, indices, [2, 20, 16], 1).dense()
        return dense.view(1, -1, 20, 16)


def test_dense_exports(tmp_path):
    rng = np.random.default_rng(2)
    flat = rng.choice(2 * 20 * 16, 100, replace=False)
    indices = np.stack([np.zeros_like(flat), flat // 320, flat // 16 % 20, flat % 16], 1).astype(np.int32)
    n = torch.export.Dim("num_voxels", min=0)
    session = export(DenseView(), (torch.randn(100, 3), torch.from_numpy(indices)), ({0: n}, {0: n}),
                     str(tmp_path / "dense.onnx"), ["features", "indices"])
    for count in (37, 0):
        features = rng.standard_normal((count, 3)).astype(np.float32)
        expected = DenseView()(torch.from_numpy(features), torch.from_numpy(indices[:count])).numpy()
        np.testing.assert_array_equal(session.run(None, {"features": features, "indices": indices[:count]})[0],
                                      expected)


class SparseNonzero(torch.nn.Module):
    def forward(self, flags):
        return sparse_nonzero(flags.reshape(-1), 16)  # the flags come as [rows, 16]


def _flag_cases(rng) -> list[np.ndarray]:
    """[rows, 16] uint8: none set, all set, the last entry only, sparse runs as on a bird's-eye grid, half set."""
    sparse = np.zeros((4000, 16), np.uint8)
    starts = rng.choice(sparse.size - 4, 300, replace=False)
    for d in range(4):
        sparse.reshape(-1)[starts + d] = 1
    last = np.zeros((3, 16), np.uint8)
    last[-1, -1] = 1
    return [np.zeros((0, 16), np.uint8), np.zeros((7, 16), np.uint8), np.ones((5, 16), np.uint8), last, sparse,
            (rng.random((900, 16)) < 0.5).astype(np.uint8)]


def test_sparse_nonzero_matches_nonzero_eager_and_in_onnxruntime(tmp_path):
    rng = np.random.default_rng(3)
    rows = torch.export.Dim("rows", min=0, max=1 << 16)  # unbounded, the exporter overflows its own size bound
    session = export(SparseNonzero(), (torch.from_numpy(_flag_cases(rng)[4]),), ({0: rows},),
                     str(tmp_path / "nonzero.onnx"), ["flags"])
    for flags in _flag_cases(rng):
        expected = np.nonzero(flags.reshape(-1))[0]
        eager = SparseNonzero()(torch.from_numpy(flags))
        assert eager.dtype == torch.int32
        np.testing.assert_array_equal(eager.numpy(), expected)
        np.testing.assert_array_equal(session.run(None, {"flags": flags})[0], expected)


class Deform(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.offsets = torch.nn.Conv2d(8, 27, 3, padding=1)
        self.dcn = DeformConv2d(8, 6, 3, padding=1)

    def forward(self, x):
        raw = self.offsets(x)
        offset, mask = raw[:, :18], torch.sigmoid(raw[:, 18:])
        return self.dcn(x, 3.0 * offset, mask)


def test_deform_conv_exports_with_dynamic_size(tmp_path):
    torch.manual_seed(0)
    module = Deform().eval()
    h, w = torch.export.Dim("height", min=2, max=512), torch.export.Dim("width", min=2, max=512)
    session = export(module, (torch.randn(1, 8, 20, 24),), ({2: h, 3: w},), str(tmp_path / "dcn.onnx"), ["x"])
    ops = {node.op_type for node in onnx.load(str(tmp_path / "dcn.onnx")).graph.node}
    assert "GridSample" in ops and "DeformConv" not in ops
    for shape in [(1, 8, 33, 17), (1, 8, 200, 176)]:
        x = torch.randn(shape)
        with torch.no_grad():
            expected = module(x).numpy()
        got = session.run(None, {"x": x.numpy()})[0]
        assert np.abs(got - expected).max() <= 1e-4


class DeformAt(Deform):
    """The same deformable convolution sampled only at the locations given (``DeformConv2d.at``)."""

    def forward(self, x, locations):
        raw = self.offsets(x)
        offset, mask = raw[:, :18], torch.sigmoid(raw[:, 18:])
        return self.dcn.at(x, 3.0 * offset, locations, mask)


def test_deform_conv_at_locations_exports_with_dynamic_count(tmp_path):
    """Exported with 5 locations on a 20 x 24 map, run on other maps with 0, 1 and 3,000 locations: the dense
    module's outputs at those locations."""
    torch.manual_seed(0)
    module = DeformAt().eval()
    h, w = torch.export.Dim("height", min=2, max=512), torch.export.Dim("width", min=2, max=512)
    session = export(module, (torch.randn(1, 8, 20, 24), torch.tensor([0, 5, 479, 5, 100])),
                     ({2: h, 3: w}, {0: torch.export.Dim("count")}), str(tmp_path / "dcn_at.onnx"), ["x", "locations"])
    rng = np.random.default_rng(0)
    for shape, count in [((1, 8, 33, 17), 0), ((1, 8, 33, 17), 1), ((1, 8, 200, 176), 3000)]:
        x = torch.randn(shape)
        locations = torch.from_numpy(rng.integers(0, shape[2] * shape[3], count))
        with torch.no_grad():
            dense = Deform.forward(module, x)
        expected = dense[0].reshape(dense.shape[1], -1)[:, locations].T.numpy()
        got = session.run(None, {"x": x.numpy(), "locations": locations.numpy()})[0]
        assert got.shape == (count, 6)
        assert count == 0 or np.abs(got - expected).max() <= 1e-4


class GeometricMeanProbability(torch.nn.Module):
    """TADH's class probability from its two logits, ``sqrt(sigmoid(p) * sigmoid(d))``, in log space."""

    def __init__(self, log_sigmoid):
        super().__init__()
        self.log_sigmoid = log_sigmoid

    def forward(self, p, d):
        return torch.exp(0.5 * (self.log_sigmoid(p) + self.log_sigmoid(d)))


@pytest.mark.parametrize("form", ["ours", "torch"])
def test_log_sigmoid_is_exact_in_onnxruntime_where_log_of_sigmoid_is_not(tmp_path, form):
    """Against the float64 definition over logits from -40 to 40: our form stays within float32 rounding in
    onnxruntime; F.logsigmoid, exported as Log(Sigmoid), is off by far more (its Sigmoid below -15)."""
    from tadp.models.layers import log_sigmoid

    fn = log_sigmoid if form == "ours" else torch.nn.functional.logsigmoid
    p = torch.linspace(-40, 40, 4001)
    d = torch.flip(p, [0])
    n = torch.export.Dim("n")
    session = export(GeometricMeanProbability(fn), (p, d), ({0: n}, {0: n}), str(tmp_path / "prob.onnx"),
                     ["p", "d"])
    got = session.run(None, {"p": p.numpy(), "d": d.numpy()})[0].astype(np.float64)
    pd, dd = p.double(), d.double()
    exact = torch.sqrt(torch.sigmoid(pd) * torch.sigmoid(dd)).numpy()
    error = float(np.abs(got - exact).max())
    if form == "ours":
        assert error < 1e-6, error
        torch.testing.assert_close(log_sigmoid(pd), torch.nn.functional.logsigmoid(pd), rtol=1e-12, atol=1e-12)
    else:  # the exporter's form: what made the trained model fail the 1e-4 gate in onnxruntime
        assert error > 1e-5, error
