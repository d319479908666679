"""The same file on a second runtime (OpenVINO, f32 and bf16) and the int8 file from ``tadp export --precision
int8``: contract, metadata, exact integer plumbing, and detections measured against float32 onnxruntime."""

from __future__ import annotations

import collections
import json

import numpy as np
import onnx
import pytest

from tadp.bench.accuracy import matched_share
from tadp.core.geometry import bev_iou
from tadp.runtime.detector import Detector
from tadp.runtime.openvino_backend import (OpenVinoCompileError, cpu_capabilities, lookups_as_gather,
                                           openvino_available, openvino_bf16_supported, voxelizer_kept_f32)
from support import FRAMES, load_frame, needs_openvino

needs_bf16_units = pytest.mark.skipif(
    not openvino_bf16_supported(),
    reason="this CPU has no bf16 units (AMX or AVX-512 BF16; OpenVINO's capabilities: "
           f"{', '.join(cpu_capabilities()) if openvino_available() else 'OpenVINO not installed'}): bf16 is "
           "refused here, which test_openvino_bf16_is_refused_without_bf16_units checks")


def _quantized(shipped_onnx, tmp_path_factory, scope, real=None):
    from tadp.export.quantize import calibration_clouds, calibration_record, quantize_int8, real_calibration_clouds

    path, _ = shipped_onnx
    out = tmp_path_factory.mktemp("int8") / f"tadp_lite_kitti_car.int8-{scope}.onnx"
    clouds, ids = real_calibration_clouds(real) if real else ([], [])
    report = quantize_int8(path, out, calibration_clouds(6) + clouds,
                           calibration=calibration_record(6, real=real, real_frames=ids), scope=scope)
    assert report.float32_nodes  # the first sparse convolution and the head outputs stay float32
    return out, report


@pytest.fixture(scope="session")
def shipped_int8(shipped_onnx, tmp_path_factory, adapt_dir):
    """The default int8 file: every Conv, ConvTranspose and MatMul but the float-kept ones, calibrated (entropy)
    on generated scans and the real adaptation frames."""
    return _quantized(shipped_onnx, tmp_path_factory, "all", adapt_dir)


@pytest.fixture(scope="session")
def shipped_int8_sparse(shipped_onnx, tmp_path_factory):
    """The sparse gather-GEMMs only in int8."""
    return _quantized(shipped_onnx, tmp_path_factory, "sparse")


def _frames(kitti_dir):
    return {f: load_frame(kitti_dir, f) for f in FRAMES}


def _detections(detector, clouds):
    results = [detector.detect(points) for points in clouds.values()]
    return [(r.array, r.scores, r.labels) for r in results]


def test_runtime_and_precision_are_checked(shipped_onnx):
    path, _ = shipped_onnx
    with pytest.raises(ValueError, match="use runtime='openvino'"):
        Detector(path, runtime="onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match="runtime must be one of"):
        Detector(path, runtime="tensorrt")
    with pytest.raises(ValueError, match="precision must be one of"):
        Detector(path, precision="fp16")


@needs_openvino
def test_openvino_f32_gives_the_onnxruntime_boxes(shipped_onnx, kitti_dir):
    path, _ = shipped_onnx
    clouds = _frames(kitti_dir)
    reference = Detector(path, threads=2)
    other = Detector(path, threads=2, runtime="openvino", precision="f32")
    assert other.runtime == "openvino" and other.metadata.preset == reference.metadata.preset
    for points in clouds.values():
        a, b = reference.raw(points), other.raw(points)
        assert b[2].dtype == np.int64 and b[0].shape[1:] == (7,)
        # Before NMS: the same candidates (top-K after the threshold), scores within 5e-4.
        assert len(a[0]) == len(b[0])
        if len(a[0]):
            matched, total = matched_share([a], [b], min_iou=0.99)
            assert matched == total
            np.testing.assert_allclose(np.sort(a[1]), np.sort(b[1]), atol=5e-4)


@needs_openvino
def test_openvino_lookups_become_gathers_only_where_1d():
    """``lookups_as_gather``: GatherElements of a 1-D table is Gather on axis 0; a 2-D one is left alone."""
    import openvino as ov
    from onnx import TensorProto, helper

    info = helper.make_tensor_value_info
    graph = helper.make_graph(
        [helper.make_node("GatherElements", ["table", "index"], ["looked_up"], axis=0),
         helper.make_node("GatherElements", ["grid", "grid_index"], ["picked"], axis=1)], "lookups",
        [info("table", TensorProto.INT32, [None]), info("index", TensorProto.INT32, [None]),
         info("grid", TensorProto.FLOAT, [None, 5]), info("grid_index", TensorProto.INT64, [None, 3])],
        [info("looked_up", TensorProto.INT32, None), info("picked", TensorProto.FLOAT, None)])
    data = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()
    core = ov.Core()
    model = core.read_model(data, b"")
    assert lookups_as_gather(model) == 1
    kinds = sorted(node.get_type_name() for node in model.get_ordered_ops() if "Gather" in node.get_type_name())
    assert kinds == ["Gather", "GatherElements"]
    rng = np.random.default_rng(0)
    table = rng.integers(-2**31, 2**31 - 1, 1000, dtype=np.int64).astype(np.int32)
    index = rng.integers(0, 1000, 5000).astype(np.int32)
    grid = rng.standard_normal((7, 5)).astype(np.float32)
    grid_index = rng.integers(0, 5, (7, 3))
    compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    looked_up, picked = compiled({"table": table, "index": index, "grid": grid, "grid_index": grid_index}).to_tuple()
    np.testing.assert_array_equal(looked_up, table[index])
    np.testing.assert_array_equal(picked, np.take_along_axis(grid, grid_index, axis=1))


@needs_openvino
def test_openvino_lookup_rewrite_changes_no_output(shipped_onnx, kitti_dir):
    """The shipped graph compiled with and without the rewrite: every output identical, bit for bit."""
    import openvino as ov

    path, _ = shipped_onnx
    core = ov.Core()
    outputs = []
    for rewrite in (False, True):
        model = core.read_model(str(path))
        if rewrite:
            assert lookups_as_gather(model) > 20  # 46 in the shipped preset's graph
        compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": 2})
        outputs.append([[np.asarray(t).copy() for t in compiled({"points": load_frame(kitti_dir, f)}).to_tuple()]
                        for f in ("000002", "000008")])
    for plain, rewritten in zip(*outputs):
        assert len(plain[0]) > 0
        for a, b in zip(plain, rewritten):
            np.testing.assert_array_equal(a, b)


@needs_openvino
def test_openvino_bf16_is_refused_without_bf16_units(shipped_onnx, kitti_dir, monkeypatch):
    """Without AMX or AVX-512 BF16, OpenVINO compiles a bf16 request in f32 and says nothing (seen on an AVX2 AMD
    EPYC: no operator of the runtime model in bf16); asked for bf16 there, the runtime refuses in words, and
    ``tadp accuracy`` leaves the combination out. Simulated on any CPU, by the capabilities OpenVINO reports."""
    from tadp.bench.accuracy import combinations
    from tadp.runtime import openvino_backend

    path, _ = shipped_onnx
    monkeypatch.setattr(openvino_backend, "cpu_capabilities", lambda: ["FP32", "INT8", "BIN", "EXPORT_IMPORT"])
    assert not openvino_backend.openvino_bf16_supported()
    with pytest.raises(OpenVinoCompileError) as error:
        Detector(path, threads=2, runtime="openvino", precision="bf16")
    message = str(error.value)
    assert path.name in message and "no bf16 units" in message and "FP32, INT8, BIN, EXPORT_IMPORT" in message
    assert "Use precision 'f32'" in message
    assert len(Detector(path, threads=2, runtime="openvino", precision="f32").detect(
        load_frame(kitti_dir, "000008")).scores) > 0
    names = [c.name for c in combinations({"f32": path, "int8": path}, openvino=True, bf16=False)]
    assert names == ["f32 file, onnxruntime f32", "f32 file, openvino f32", "int8 file, onnxruntime f32",
                     "int8 file, openvino f32"]


@needs_openvino
@needs_bf16_units
def test_openvino_bf16_finds_what_f32_finds(shipped_onnx, kitti_dir):
    path, _ = shipped_onnx
    clouds = _frames(kitti_dir)
    reference = _detections(Detector(path, threads=2), clouds)
    bf16 = _detections(Detector(path, threads=2, runtime="openvino", precision="bf16"), clouds)
    matched, total = matched_share(reference, bf16)
    # Measured: 27 of 27, scores within 0.0042, BEV IoU >= 0.946 (with the voxelizer in bf16: 18 of 27).
    assert total >= 10 and matched == total, (matched, total)
    for (ref_boxes, ref_scores, _), (boxes, scores, _) in zip(reference, bf16):
        if len(ref_boxes):
            iou = bev_iou(ref_boxes, boxes)
            assert iou.max(axis=1).min() >= 0.9
            np.testing.assert_allclose(scores[iou.argmax(axis=1)], ref_scores, atol=0.02)


@needs_openvino
@needs_bf16_units
def test_openvino_bf16_keeps_the_voxelizer_f32(shipped_onnx):
    """Under bf16 every float operator of the voxelizer (the graph's head) runs in f32, and the added output
    leaves the file's outputs where they were."""
    import openvino as ov

    path, _ = shipped_onnx
    core = ov.Core()
    model = core.read_model(str(path))
    file_outputs = [o.get_any_name() for o in model.outputs]
    kept = voxelizer_kept_f32(model)
    assert len(kept) == 1, kept  # the voxel features
    assert [o.get_any_name() for o in model.outputs[:len(file_outputs)]] == file_outputs
    head, stack = set(), [model.outputs[-1].get_node().input_value(0).get_node()]
    while stack:  # the kept tensor's ancestors
        node = stack.pop()
        if node.get_friendly_name() not in head:
            head.add(node.get_friendly_name())
            stack += [node.input_value(i).get_node() for i in range(node.get_input_size())]
    compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "bf16", "INFERENCE_NUM_THREADS": 2})
    precisions = {op.get_friendly_name(): op.get_rt_info()["runtimePrecision"].astype(str)
                  for op in compiled.get_runtime_model().get_ordered_ops()}
    ran = {name: precisions[name] for name in head if name in precisions}
    assert len(ran) > 20 and "f32" in ran.values()
    assert not [name for name, precision in ran.items() if precision == "bf16"]


def test_int8_file_is_standard_and_keeps_the_integer_plumbing(shipped_onnx, shipped_int8, shipped_int8_sparse):
    fp32_path, _ = shipped_onnx
    path, report = shipped_int8
    model, fp32 = onnx.load(str(path)), onnx.load(str(fp32_path))
    assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}
    props = {p.key: p.value for p in model.metadata_props}
    assert props["tadp.precision"] == "int8"
    calibration = json.loads(props["tadp.calibration"])
    assert calibration["frames"] == 10 and calibration["real"]["frames"] == ["000076", "000134", "000142", "000217"]
    assert calibration["method"] == "entropy" and calibration["activations"] == "uint8 per-tensor"
    assert calibration["weights"] == "int8 per-channel symmetric, 7-bit"
    # Every Conv and ConvTranspose and every MatMul with a weight initializer now reads dequantized inputs, but
    # for those kept in float32: the first (raw point features in), those no arithmetic follows (head outputs),
    # and those whose input range spreads too far over the frames (MSFA's scale mapping and the head behind it).
    initializers = {i.name for i in fp32.graph.initializer}
    weighted = [n for n in fp32.graph.node if n.op_type in ("Conv", "ConvTranspose")
                or (n.op_type == "MatMul" and any(x in initializers for x in n.input))]
    kept = set(report.float32_nodes)
    assert weighted[0].name in kept and calibration["float32_nodes"] == report.float32_nodes
    head_outputs = {n.name for n in fp32.graph.node if n.name.startswith("node_conv2d")} & kept
    assert len(head_outputs) >= 4  # classes, residuals, directions, IoU
    # Each sparse GEMM and its bias are one Gemm, under the float32 file's MatMul name (matmul_bias_to_gemm).
    op_of = {n.name: n.op_type for n in model.graph.node}
    sparse_gemms = [n.name for n in weighted if n.op_type == "MatMul" and op_of[n.name] == "Gemm"]
    assert len(sparse_gemms) == 12
    assert report.quantized_nodes == dict(collections.Counter(op_of[n.name] for n in weighted if n.name not in kept))
    # The sparse backbone (its 11 gather-GEMMs after the first) and TFRA are int8; MSFA's scale mappings are not.
    assert report.quantized_nodes["Gemm"] == 11 and report.quantized_nodes["ConvTranspose"] == 4
    convs = [n for n in weighted if n.op_type == "Conv"]
    assert sum(n.name not in kept for n in convs[:46]) >= 44  # TFRA to its unify convolutions, but a few
    assert all(n.name in kept for n in convs[48:54])  # MSFA's six scale mappings, each reading a product
    # The sparse scope quantizes the gather-GEMMs only.
    sparse = shipped_int8_sparse[1]
    assert sparse.quantized_nodes == {"Gemm": sum(1 for n in sparse_gemms if n not in set(sparse.float32_nodes))}
    assert json.loads(sparse.metadata["tadp.calibration"])["scope"] == "sparse"
    # Only Q/DQ pairs were added and each sparse GEMM's MatMul and bias Add made one Gemm: every other operator
    # (voxelizer, index maps, decoding) is as it was.
    ops = collections.Counter(n.op_type for n in model.graph.node
                              if n.op_type not in ("QuantizeLinear", "DequantizeLinear"))
    expected = collections.Counter(n.op_type for n in fp32.graph.node)
    expected.subtract({"MatMul": 12, "Add": 12})
    expected["Gemm"] += 12
    assert ops == +expected
    # Its metadata otherwise is the float32 file's, and the runtime reads it.
    detector = Detector(path, threads=2)
    assert detector.metadata.precision == "int8" and detector.metadata.calibration["frames"] == 10
    assert Detector(fp32_path).metadata.precision == "f32"


def test_int8_boxes_against_float32(shipped_onnx, shipped_int8, kitti_dir):
    """The issue's accuracy gate on the real frames: every float32 box the graph scores 0.3 or more is found by
    the int8 file at BEV IoU >= 0.7, and the int8 file adds none at that score."""
    from tadp.core.pipeline import ScoreCalibration

    fp32_path, _ = shipped_onnx
    path, _ = shipped_int8
    clouds = _frames(kitti_dir)
    reference = _detections(Detector(fp32_path, threads=2), clouds)
    int8 = _detections(Detector(path, threads=2), clouds)
    recorded = Detector(fp32_path).metadata.score_calibration
    sure = float(ScoreCalibration(recorded["slope"], recorded["offset"])(np.array([0.3]))[0])
    kept = total = added = 0
    for (rb, rs, _), (ib, is_, _) in zip(reference, int8):
        total += int((rs >= sure).sum())
        if len(rb) and len(ib):
            iou = bev_iou(rb, ib)
            kept += int(((iou.max(1) >= 0.7) & (rs >= sure)).sum())
            added += int(((iou.max(0) < 0.5) & (is_ >= sure)).sum())
        else:
            added += int((is_ >= sure).sum())
    assert total >= 5 and (kept, added) == (total, 0), (kept, total, added)
    # The voxelizer is outside the quantized arithmetic: an empty cloud stays empty.
    assert len(Detector(path, threads=2).detect(np.zeros((0, 4), np.float32)).array) == 0


def test_boxes_before_nms_against_float32(shipped_onnx, shipped_int8, kitti_dir):
    """What ``make bench`` reports per combination on a trained model: the float32 file's boxes before NMS on
    the real frames, found by OpenVINO f32 with the same scores (to float rounding) and by the int8 file, each at
    BEV IoU >= 0.5 with its score within the int8 gate's 0.05. The graph keeps the boxes it scores at its
    threshold or more, so a box within 0.05 of it may fall under it in int8; every other box is found."""
    from tadp.bench.runtimes import pre_nms_agreement

    fp32_path, _ = shipped_onnx
    path, _ = shipped_int8
    clouds = _frames(kitti_dir)
    reference = [Detector(fp32_path, threads=2).raw(points) for points in clouds.values()]
    other = [Detector(path, threads=2).raw(points) for points in clouds.values()]
    int8 = pre_nms_agreement(reference, other)
    assert int8["total"] >= 20 and int8["matched"] >= 0.9 * int8["total"], int8
    assert 0 < int8["worst_score_difference"] < 0.05
    clear_of = Detector(fp32_path).metadata.score_threshold + 0.05
    clear = [tuple(np.asarray(a)[np.asarray(r[1]) >= clear_of] for a in r) for r in reference]
    above = pre_nms_agreement(clear, other)
    assert above["total"] >= 10 and above["matched"] == above["total"], above
    if openvino_available():
        openvino = Detector(fp32_path, threads=2, runtime="openvino", precision="f32")
        same = pre_nms_agreement(reference, [openvino.raw(points) for points in clouds.values()])
        assert same["matched"] == same["total"] == int8["total"] and same["worst_score_difference"] < 1e-4


def test_int8_file_passes_the_int8_parity_gate(shipped_onnx, shipped_int8, kitti_dir, tmp_path):
    """``tadp parity`` on the whole-network int8 file against PyTorch on every real frame and the odd clouds:
    the int8 gate (its stages are not compared; the boxes the graph scores 0.3 or more found at BEV IoU >= 0.5,
    every matched score within 0.05)."""
    from tadp.export.parity import robustness_clouds, run_parity

    _, checkpoint = shipped_onnx
    path, _ = shipped_int8
    clouds = _frames(kitti_dir)
    clouds |= robustness_clouds(clouds["000008"], np.random.default_rng(0))
    report = run_parity(path, clouds, checkpoint=checkpoint, workdir=tmp_path)
    assert report.gate["name"] == "int8" and report.ok, report.summary()
    assert sum(c.boxes_torch for c in report.clouds if c.name in FRAMES) >= 5


@needs_openvino
def test_int8_file_runs_on_openvino(shipped_int8, kitti_dir):
    path, _ = shipped_int8
    points = load_frame(kitti_dir, "000008")
    reference = _detections(Detector(path, threads=2), {"f": points})
    openvino = _detections(Detector(path, threads=2, runtime="openvino", precision="f32"), {"f": points})
    matched, total = matched_share(reference, openvino)
    assert total >= 1 and matched / total >= 0.9, (matched, total)


@needs_openvino
def test_int8_all_file_in_openvino_bf16_runs_or_says_why(shipped_int8, kitti_dir):
    """``--int8-scope all`` under OpenVINO bf16: where the CPU plugin compiles it (AVX-512 BF16 without AMX), it
    runs; on a Xeon with AMX it cannot (OpenVINO 2026.4: "No suitable implementations"), and then the error is a
    typed ValueError that names the file, the precision and the way out, not OpenVINO's bare RuntimeError. A CPU
    without bf16 units refuses bf16 for every file (the test above)."""
    path, _ = shipped_int8
    points = load_frame(kitti_dir, "000008")
    f32 = Detector(path, threads=2, runtime="openvino", precision="f32").detect(points)  # compiles and runs
    assert np.isfinite(f32.scores).all() and np.isfinite(f32.array).all()
    try:
        detector = Detector(path, threads=2, runtime="openvino", precision="bf16")
    except OpenVinoCompileError as error:
        message = str(error)
        assert path.name in message and "precision bf16" in message and "Use precision 'f32'" in message
        assert ("int8 file" in message) == openvino_bf16_supported()
        return
    assert np.isfinite(detector.detect(points).scores).all()


def test_matched_share_by_hand():
    box = np.array([[10.0, 0, -1, 4, 2, 1.5, 0]])
    shifted = box + np.array([[0.2, 0, 0, 0, 0, 0, 0]])  # BEV IoU 3.8 * 2 / (4.2 * 2) = 0.905
    far = box + np.array([[3.0, 0, 0, 0, 0, 0, 0]])  # IoU 1 / 7
    one = (box, np.array([0.9]), np.array([0]))
    assert matched_share([one], [(shifted, np.array([0.5]), np.array([0]))]) == (1, 1)
    assert matched_share([one], [(shifted, np.array([0.5]), np.array([1]))]) == (0, 1)  # another label
    assert matched_share([one], [(far, np.array([0.5]), np.array([0]))]) == (0, 1)
    two = (np.concatenate([box, box]), np.array([0.9, 0.8]), np.array([0, 0]))
    assert matched_share([two], [(shifted, np.array([0.5]), np.array([0]))]) == (1, 2)  # matched once only
    assert matched_share([one], [(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64))]) == (0, 1)


def test_box_noise_by_hand():
    """The root mean square of matched boxes' differences per parameter, a yaw half a turn apart counted as the
    same box, and the pairs' mean 3-D IoU."""
    from tadp.bench.accuracy import box_noise

    box = np.array([[10.0, 0, -1, 4, 2, 1.5, 0.0]])
    moved = box + np.array([[0.2, 0, 0, 0, 0, 0, np.pi + 0.1]])  # the same box turned half a turn, then 0.1 rad
    far = box + np.array([[3.0, 0, 0, 0, 0, 0, 0]])  # BEV IoU 1 / 7: not matched
    reference = [(box, np.array([0.9]), np.array([0])), (box, np.array([0.8]), np.array([0]))]
    other = [(moved, np.array([0.6]), np.array([0])), (far, np.array([0.8]), np.array([0]))]
    noise = box_noise(reference, other)
    assert noise["pairs"] == 1
    rms = noise["rms"]
    assert rms["x"] == pytest.approx(0.2) and rms["yaw"] == pytest.approx(0.1) and rms["score"] == pytest.approx(0.3)
    assert rms["y"] == rms["z"] == rms["l"] == rms["w"] == rms["h"] == 0
    from tadp.core.geometry import iou_3d

    assert noise["mean_iou_3d"] == pytest.approx(float(iou_3d(box, moved)[0, 0])) and 0.8 < noise["mean_iou_3d"] < 0.9
    assert box_noise(reference, [(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64))] * 2)["pairs"] == 0


def _labels_as_detections(root, frames, rank: int = 0) -> dict:
    """A generated split's cars as detections, in the LiDAR frame, each with its own score (``rank`` shifts
    them, so two splits' scores interleave when pooled)."""
    from tadp.core.kitti import Calibration, camera_to_lidar_boxes, read_labels

    predictions = {}
    for frame in frames:
        cars = [o for o in read_labels(root / "label_2" / f"{frame}.txt") if o.type == "Car"]
        calib = Calibration.from_file(root / "calib" / f"{frame}.txt")
        boxes = camera_to_lidar_boxes(np.array([o.camera_box for o in cars]), calib).astype(np.float32)
        scores = (0.99 - 0.01 * np.arange(len(boxes)) - 0.001 * (len(predictions) + rank)).astype(np.float32)
        predictions[frame] = (boxes, scores, np.zeros(len(boxes), np.int64))
    return predictions


def test_jittered_ap40_moves_the_boxes_only(tmp_path):
    """A generated split's labels as detections (distinct scores): unmoved they score what the evaluator gives
    them; moved by 0.3 m of noise per parameter their 3-D IoU falls under 0.7 and so does the AP; the same seeds
    give the same figures, and the caller's boxes stay where they were."""
    from tadp.bench.accuracy import BOX_PARAMETERS, jittered_ap40
    from tadp.core.evaluation import evaluate_frames
    from tadp.models.training.synth import write_dataset

    write_dataset(tmp_path, 4, seed=900_000, progress=False)
    frames = sorted(p.stem for p in (tmp_path / "label_2").glob("*.txt"))
    predictions = _labels_as_detections(tmp_path, frames)
    given = {frame: boxes.copy() for frame, (boxes, _, _) in predictions.items()}
    exact = evaluate_frames(tmp_path, predictions, frames, ("Car",))["3d_AP40_moderate"]
    still = jittered_ap40(tmp_path, predictions, frames, ("Car",), dict.fromkeys(BOX_PARAMETERS, 0.0), seeds=2)
    assert still == [exact, exact] and exact > 20
    moved = jittered_ap40(tmp_path, predictions, frames, ("Car",), dict.fromkeys(BOX_PARAMETERS, 0.3), seeds=2)
    assert all(ap < exact - 20 for ap in moved)
    assert jittered_ap40(tmp_path, predictions, frames, ("Car",), dict.fromkeys(BOX_PARAMETERS, 0.3), seeds=2) == moved
    assert all(np.array_equal(predictions[f][0], given[f]) for f in frames)


def test_pooled_splits_evaluate_as_one_folder(tmp_path):
    """Two generated splits whose frames share names, one with its detections moved off by a few decimetres:
    pooled, they give what one folder holding every frame (renamed apart, copied on disk) gives, which is neither
    split's AP nor their mean."""
    import shutil

    from tadp.core.evaluation import evaluate_frames, evaluate_pooled
    from tadp.models.training.synth import write_dataset

    parts = []
    for k, seed in enumerate((900_000, 910_000)):
        root = write_dataset(tmp_path / f"split{k}", 3, seed=seed, progress=False)
        frames = sorted(p.stem for p in (root / "label_2").glob("*.txt"))
        predictions = _labels_as_detections(root, frames, rank=5 * k)
        if k:
            rng = np.random.default_rng(0)
            for boxes, _, _ in predictions.values():
                boxes[:, :3] += rng.normal(size=(len(boxes), 3)).astype(np.float32) * 0.25
        parts.append((root, predictions, frames))
    merged, merged_predictions = tmp_path / "merged", {}
    for sub in ("velodyne", "label_2", "calib"):
        (merged / sub).mkdir(parents=True)
    for k, (root, predictions, frames) in enumerate(parts):
        for frame in frames:
            name = f"{100 * k + int(frame):06d}"
            for sub, suffix in (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt")):
                shutil.copy(root / sub / f"{frame}{suffix}", merged / sub / f"{name}{suffix}")
            merged_predictions[name] = predictions[frame]
    pooled = evaluate_pooled(parts, ("Car",))
    one = evaluate_frames(merged, merged_predictions, sorted(merged_predictions), ("Car",))
    assert pooled["3d_AP40_moderate"] == pytest.approx(one["3d_AP40_moderate"])
    assert pooled["recall"] == one["recall"]
    each = [evaluate_frames(*part, ("Car",))["3d_AP40_moderate"] for part in parts]
    assert each[0] > each[1] + 10  # the moved split loses boxes at IoU 0.7
    assert all(abs(pooled["3d_AP40_moderate"] - v) > 1 for v in [*each, float(np.mean(each))])


def test_held_out_table_by_hand():
    """The table of further held-out splits: each split's AP40 with its delta, the mean's and the pooled delta
    against the reference's (the first row)."""
    from tadp.bench.accuracy import to_markdown

    def row(file, aps, pooled):
        return {"file": file, "runtime": "onnxruntime", "precision": "f32", "ms_median": 1.0,
                "val": {"3d_AP40_moderate": aps[0]}, "val_matched": [1, 1], "ap40_3d_delta": 0.0,
                "held_out": [{"dir": f"runs/synth/s{i}", "frames": 200, "3d_AP40_moderate": ap}
                             for i, ap in enumerate(aps)],
                "pooled": {"frames": 400, "3d_AP40_moderate": pooled}}

    report = {"val_dir": "runs/synth/s0", "val_frames": 200, "kitti_dir": None, "threads": 2,
              "rows": [row("f32", [91.0, 93.0], 92.5), row("int8", [89.0, 93.5], 92.0)]}
    lines = [line for line in to_markdown(report).splitlines() if line.startswith("| int8")]
    assert lines[-1] == "| int8 | onnxruntime | f32 | 89.00 (-2.00) | 93.50 (+0.50) | 91.25 | -0.75 | 92.00 | -0.50 |"
    assert "on each of 2 held-out synthetic splits" in to_markdown(report)
    report["rows"] = [{k: v for k, v in r.items() if k not in ("held_out", "pooled")} for r in report["rows"]]
    assert "held-out synthetic splits" not in to_markdown(report)


def test_scaled_noise_table_by_hand():
    """The reference's AP40 with its boxes moved by fractions of a combination's noise: each cell the lowest and
    highest over the seeds and how many fall more than 1.0 below the reference's; a noiseless row gets none."""
    from tadp.bench.accuracy import to_markdown

    rms = dict.fromkeys(("x", "y", "z", "l", "w", "h", "yaw", "score"), 0.02)
    base = {"runtime": "onnxruntime", "precision": "f32", "ms_median": 1.0, "val_matched": [1, 1],
            "ap40_3d_delta": 0.0}
    reference = dict(base, file="f32", val={"3d_AP40_moderate": 91.7})
    noisy = dict(base, file="int8", val={"3d_AP40_moderate": 89.7},
                 box_noise={"pairs": 10, "rms": rms, "mean_iou_3d": 0.97},
                 jittered_reference_ap40=[89.5, 89.2, 89.3],
                 jittered_reference_ap40_scaled={"0.1": [91.7, 91.6, 89.4], "0.5": [90.7, 90.69, 91.62]})
    still = dict(noisy, file="f32", runtime="openvino", box_noise={"pairs": 10, "rms": dict.fromkeys(rms, 0.0),
                                                                 "mean_iou_3d": 1.0})
    report = {"val_dir": "runs/synth/val", "val_frames": 200, "kitti_dir": None, "threads": 2,
              "rows": [reference, still, noisy]}
    text = to_markdown(report)
    assert "the seeds of 3 that fall more than 1.0 below the reference's 91.70" in text
    assert "| file | runtime | precision | 10 % of its noise | 50 % of its noise | all of it |" in text
    rows = [line for line in text.split("moved by a fraction")[1].splitlines() if line.startswith("| f32") or
            line.startswith("| int8")]
    assert rows == ["| int8 | onnxruntime | f32 | 89.40-91.70 (1/3) | 90.69-91.62 (1/3) | 89.20-89.50 (3/3) |"]
