"""The exported file: its contract, operators, metadata, the torch-free runtime, and parity on real frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from tadp.export.onnx_export import export_onnx
from tadp.export.parity import robustness_clouds, run_parity
from tadp.models import build_model
from tadp.runtime.contract import ContractError, check_contract
from tadp.runtime.detector import Detector, InputError
from support import FRAMES, load_frame

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "tadp_lite_kitti_car.safetensors"


def test_contract_operators_and_opset(shipped_onnx):
    path, _ = shipped_onnx
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [18]
    assert not any(n.op_type == "DeformConv" for n in model.graph.node)  # DCN is grid_sample + GEMM
    operators = {n.op_type for n in model.graph.node}
    assert "GridSample" in operators and "NonZero" in operators
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    check_contract(session)
    (points,) = session.get_inputs()
    assert points.name == "points" and points.shape == ["num_points", 4] and points.type == "tensor(float)"
    assert [(o.name, o.type) for o in session.get_outputs()] == [
        ("boxes", "tensor(float)"), ("scores", "tensor(float)"), ("labels", "tensor(int64)")]
    assert session.get_outputs()[0].shape == ["num_detections", 7]


def test_unsimplified_copy_is_the_same_graph_before_simplification(shipped_onnx, kitti_dir):
    """The benchmark's profiling file comes from the production file's own trace: same contract and metadata,
    more nodes (the exporter's, not the simplifier's), and the same outputs."""
    path, _ = shipped_onnx
    copy = path.with_suffix(".unsimplified.onnx")
    simplified, unsimplified = onnx.load(str(path)), onnx.load(str(copy))
    assert {p.key: p.value for p in unsimplified.metadata_props} == {p.key: p.value for p in simplified.metadata_props}
    assert len(unsimplified.graph.node) > len(simplified.graph.node)
    sessions = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (path, copy)]
    check_contract(sessions[1])
    points = load_frame(kitti_dir, "000008")
    a, b = (s.run(None, {"points": points}) for s in sessions)
    assert len(a[0]) > 0
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)


def identity_model(graph) -> bytes:
    # The opset named: onnx's default follows its newest release (1.24: 29), which onnxruntime may not run yet.
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def test_contract_violations_are_typed(tmp_path):
    x = helper.make_tensor_value_info("cloud", TensorProto.FLOAT, ["n", 4])
    y = helper.make_tensor_value_info("boxes", TensorProto.FLOAT, ["n", 4])
    graph = helper.make_graph([helper.make_node("Identity", ["cloud"], ["boxes"])], "g", [x], [y])
    session = ort.InferenceSession(identity_model(graph), providers=["CPUExecutionProvider"])
    with pytest.raises(ContractError, match="input names"):
        check_contract(session)
    x = helper.make_tensor_value_info("points", TensorProto.FLOAT, [100, 4])
    graph = helper.make_graph([helper.make_node("Identity", ["points"], ["boxes"])], "g", [x], [y])
    session = ort.InferenceSession(identity_model(graph), providers=["CPUExecutionProvider"])
    with pytest.raises(ContractError, match="fixed at 100"):
        check_contract(session)


def test_metadata_carries_what_the_runtime_needs(shipped_onnx):
    from tadp.export.onnx_export import file_sha256

    path, checkpoint = shipped_onnx
    assert checkpoint is not None, "the shipped checkpoint is committed"
    detector = Detector(path, threads=1)
    meta = detector.metadata
    assert meta.preset == "tadp_lite_kitti_car" and meta.class_names == ("Car",)
    assert meta.point_range == (0.0, -40.0, -3.0, 70.4, 40.0, 1.0) and meta.voxel_size == (0.1, 0.1, 0.1)
    assert meta.weights == f"trained checkpoint {checkpoint.name}" and meta.checkpoint_sha256 == file_sha256(checkpoint)
    assert {"torch", "onnx", "onnxruntime", "onnxsim", "opset"} <= set(meta.versions)
    assert json.loads(meta.raw["tadp.anchors"])[0]["size"] == [3.9, 1.6, 1.56]
    assert meta.nms_iou == 0.01 and meta.max_detections == 100


def test_runtime_runs_without_torch(shipped_onnx, kitti_dir):
    path, _ = shipped_onnx
    code = (
        "import sys, numpy as np\n"
        "from tadp.runtime.detector import Detector\n"
        f"points = np.fromfile({str(kitti_dir / 'velodyne' / '000008.bin')!r}, np.float32).reshape(-1, 4)\n"
        f"result = Detector({str(path)!r}, threads=1).detect(points)\n"
        "assert 'torch' not in sys.modules, 'the runtime imported torch'\n"
        "print(result.num_points, len(result.boxes))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "17238"


def test_runtime_rejects_malformed_points(shipped_onnx):
    detector = Detector(shipped_onnx[0], threads=1)
    for bad in (np.zeros((10, 3), np.float32), np.zeros(8, np.float32), np.array([["a"] * 4])):
        with pytest.raises(InputError):
            detector.detect(bad)
    assert detector.detect(np.zeros((0, 4), np.float32)).boxes == []
    assert detector.detect(np.zeros((5, 6), np.float64)).num_points == 5  # extra columns dropped


def test_the_stages_adapter_leads_with_the_models_own_predictions(kitti_dir):
    """run_parity takes its reference boxes from the stages graph's PyTorch twin: they must be predict's own
    (were they not, the production file, exported from predict, would fail parity against them)."""
    import torch

    from tadp.export.adapters import StagesAdapter

    model = build_model("tadp_lite_kitti_car", SHIPPED if SHIPPED.exists() else None).eval()
    points = torch.from_numpy(load_frame(kitti_dir, "000002"))
    with torch.no_grad():
        predicted = model.predict(points)
        staged = StagesAdapter(model)(points)[:3]
    assert len(predicted[0]) > 0
    for a, b in zip(predicted, staged):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_parity_of_the_shipped_model(kitti_dir, shipped_onnx, tmp_path):
    # The session's shipped file, exported with a generated cloud: every real frame is one it never saw.
    path, checkpoint = shipped_onnx
    clouds = {f: load_frame(kitti_dir, f) for f in FRAMES}
    clouds |= robustness_clouds(clouds["000008"], np.random.default_rng(0))
    report = run_parity(path, clouds, checkpoint=checkpoint, workdir=tmp_path)
    print(report.summary())
    assert report.ok, report.summary()
    if checkpoint is not None:  # a trained model must actually find cars on the real frames
        assert sum(c.boxes_torch for c in report.clouds if c.name in FRAMES) > 0


@pytest.mark.slow
def test_parity_of_the_full_size_model(kitti_dir, tmp_path):
    # The same graph code as the shipped model (all seven frames and the odd clouds above) at the paper's sizes:
    # the camera-view frame and the full sweep with the most voxels.
    clouds = {f: load_frame(kitti_dir, f) for f in ("000008", "000005")}
    path = tmp_path / "tadp_kitti_car.onnx"
    export_onnx(build_model("tadp_kitti_car"), path, clouds["000008"])  # exported with one, validated on both
    props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    assert "NOT TRAINED" in props["tadp.weights"] and props["tadp.checkpoint_sha256"] == ""
    report = run_parity(path, clouds, workdir=tmp_path)
    print(report.summary())
    assert report.ok, report.summary()


def test_loose_gates_count_the_boxes_scored_at_least_their_sure_score():
    """int8: a reference box under the gate's sure score may be missed (it crosses the threshold under int8
    rounding); one at or above it may not; the matched boxes' scores are held either way."""
    from tadp.export.parity import TOLERANCES, _match_boxes

    gate = TOLERANCES["int8"]
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], np.float32)
    labels = np.zeros(2, np.int64)
    scores = np.array([0.8, 0.15], np.float32)
    ok = _match_boxes(boxes, scores, labels, boxes[:1], scores[:1] + 0.01, labels[:1], gate)
    assert ok[2] and "1 of 1 scored >= 0.3" in ok[3]
    missed_sure = _match_boxes(boxes, scores, labels, boxes[1:], scores[1:], labels[1:], gate)
    assert not missed_sure[2]
    off_score = _match_boxes(boxes, scores, labels, boxes, scores + np.float32(0.06), labels, gate)
    assert not off_score[2]
    # Only boxes under the sure score in the reference, none found: nothing that had to be found is missing.
    assert _match_boxes(boxes[1:], scores[1:], labels[1:], boxes[:0], scores[:0], labels[:0], gate)[2]
    assert not _match_boxes(boxes, scores, labels, boxes[:0], scores[:0], labels[:0], gate)[2]
    # bf16 counts every box.
    assert not _match_boxes(boxes, scores, labels, boxes[:1], scores[:1], labels[:1], TOLERANCES["bf16"])[2]
