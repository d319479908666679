"""The int8 quantizer's own rules on small hand-built graphs: activation ranges per calibration method against
numpy, the spread rule that keeps a node in float32, and the data movement that runs on uint8."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from tadp.export.quantize import (CALIBRATION_METHODS, _movement_into, activation_ranges, float_kept_nodes,
                                  range_spread)


def _save(tmp_path, nodes, inits, output="y", name="g.onnx"):
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["n", 4])],
                              [helper.make_tensor_value_info(output, TensorProto.FLOAT, ["n", None])],
                              [numpy_helper.from_array(v, k) for k, v in inits.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    onnx.checker.check_model(model)
    path = tmp_path / name
    onnx.save(model, str(path))
    return path, model


@pytest.fixture
def matmul_file(tmp_path):
    w = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    path, _ = _save(tmp_path, [helper.make_node("MatMul", ["points", "w"], ["y"], name="mm")], {"w": w})
    return path, w


def _clouds():
    rng = np.random.default_rng(1)
    # Frames of different sizes and loudness, one empty: a point-cloud graph's tensors change shape per frame.
    return [rng.normal(0, scale, (n, 4)).astype(np.float32) for n, scale in ((50, 1.0), (7, 5.0), (300, 0.5))]


def test_minmax_and_moving_average_ranges_against_numpy(matmul_file):
    path, w = matmul_file
    clouds = _clouds()
    outputs = [c @ w for c in clouds]
    ranges, maxima = activation_ranges(path, clouds, "minmax")
    assert ranges["y"] == pytest.approx((min(o.min() for o in outputs), max(o.max() for o in outputs)), rel=1e-6)
    assert ranges["points"] == pytest.approx((min(c.min() for c in clouds), max(c.max() for c in clouds)), rel=1e-6)
    assert maxima["y"] == pytest.approx([np.abs(o).max() for o in outputs], rel=1e-6)
    averaged, _ = activation_ranges(path, clouds, "moving-average")
    assert averaged["y"] == pytest.approx((np.mean([o.min() for o in outputs]), np.mean([o.max() for o in outputs])),
                                          rel=1e-6)


@pytest.mark.parametrize("method", ["percentile", "entropy"])
def test_histogram_ranges_lie_within_the_extremes(matmul_file, method):
    path, w = matmul_file
    clouds = _clouds() + [np.zeros((0, 4), np.float32)]  # an empty frame is left out, not an error
    lo, hi = activation_ranges(path, clouds, "minmax")[0]["y"]
    ranges, maxima = activation_ranges(path, clouds, method)
    got_lo, got_hi = ranges["y"]
    # Each frame's extremes come from the same pass (the spread rule reads them), the empty frame left out.
    assert maxima["y"] == pytest.approx([np.abs(c @ w).max() for c in clouds if len(c)], rel=1e-6)
    assert lo <= got_lo < 0 < got_hi <= hi
    # The loud 7-point frame is 2 % of the values: a histogram method clips it, min / max does not.
    assert got_hi - got_lo < hi - lo


def test_unknown_method_is_refused(matmul_file):
    assert "entropy" in CALIBRATION_METHODS
    with pytest.raises(ValueError, match="calibration method must be one of"):
        activation_ranges(matmul_file[0], _clouds(), "kl")


def test_range_spread():
    maxima = [0.0] + [float(m) for m in range(1, 12)]  # zero frames (nothing there) do not count
    assert range_spread(maxima) == pytest.approx(np.quantile(maxima[1:], 0.9) / np.quantile(maxima[1:], 0.1))
    assert range_spread([2.0, 8.0]) == pytest.approx(7.4 / 2.6)
    assert range_spread([3.0]) == 1.0 and range_spread([]) == 1.0 and range_spread([0.0, 0.0]) == 1.0


def _chain(tmp_path):
    """points -> MatMul a -> Relu -> Mul (its square) -> MatMul b -> MatMul c -> y."""
    rng = np.random.default_rng(2)
    inits = {k: rng.normal(size=(4, 4)).astype(np.float32) for k in ("wa", "wb", "wc")}
    nodes = [helper.make_node("MatMul", ["points", "wa"], ["a"], name="a"),
             helper.make_node("Relu", ["a"], ["r"], name="relu"),
             helper.make_node("Mul", ["r", "r"], ["sq"], name="square"),
             helper.make_node("MatMul", ["sq", "wb"], ["b"], name="b"),
             helper.make_node("MatMul", ["b", "wc"], ["y"], name="c")]
    return _save(tmp_path, nodes, inits)[1]


def test_float_kept_nodes_first_last_and_spread(tmp_path):
    model = _chain(tmp_path)
    assert float_kept_nodes(model) == ["a", "c"]  # the first reads the points; nothing follows the last
    maxima = {"points": [1.0, 1.0], "sq": [0.1, 0.2, 40.0, 80.0], "b": [1.0, 3.0]}
    assert range_spread(maxima["sq"]) == pytest.approx(68.0 / 0.13)
    assert float_kept_nodes(model, frame_maxima=maxima) == ["a", "c", "b"]  # its input spreads 520x
    assert float_kept_nodes(model, frame_maxima=maxima, max_spread=600.0) == ["a", "c"]
    assert float_kept_nodes(model, first=False, last=False, frame_maxima=maxima) == ["b"]


def test_movement_into_a_quantized_matmul(tmp_path):
    """The sparse convolution's ``Concat (zero row) -> Gather -> Reshape -> MatMul``: the chain is taken; a Gather
    whose output also reaches a float node is not."""
    rng = np.random.default_rng(3)
    inits = {"zero": np.zeros((1, 4), np.float32), "idx": np.array([[0, 1], [2, 0]], np.int64),
             "shape": np.array([-1, 8], np.int64), "w": rng.normal(size=(8, 2)).astype(np.float32),
             "idx2": np.array([0], np.int64)}
    nodes = [helper.make_node("Concat", ["points", "zero"], ["padded"], axis=0, name="cat"),
             helper.make_node("Gather", ["padded", "idx"], ["gathered"], axis=0, name="gather"),
             helper.make_node("Reshape", ["gathered", "shape"], ["rows"], name="reshape"),
             helper.make_node("MatMul", ["rows", "w"], ["mm"], name="mm"),
             helper.make_node("Gather", ["points", "idx2"], ["picked"], axis=0, name="shared_gather"),
             helper.make_node("Relu", ["picked"], ["p"], name="float_user"),
             helper.make_node("MatMul", ["picked", "w4"], ["mm2"], name="mm2"),
             helper.make_node("Concat", ["mm", "p"], ["y"], axis=1, name="out")]
    inits["w4"] = rng.normal(size=(4, 1)).astype(np.float32)
    nodes[-1] = helper.make_node("Add", ["mm2", "p"], ["s"], name="add")
    nodes.append(helper.make_node("Concat", ["mm", "mm"], ["y"], axis=1, name="out"))
    _, model = _save(tmp_path, nodes, inits)
    quantized = [n for n in model.graph.node if n.name in ("mm", "mm2")]
    assert sorted(n.name for n in _movement_into(model, quantized)) == ["cat", "gather", "reshape"]


def test_elementwise_region_between_quantized_nodes(tmp_path):
    """A residual sum and a sigmoid gate of quantized convolutions' outputs join the uint8 region; a product
    that reads a float-kept node does not, nor does anything after it."""
    from tadp.export.quantize import _elementwise_region

    rng = np.random.default_rng(4)
    inits = {k: rng.normal(size=(4, 4)).astype(np.float32) for k in ("wa", "wb", "wk")}
    inits["bias"] = np.ones(4, np.float32)
    nodes = [helper.make_node("MatMul", ["points", "wa"], ["a"], name="a"),
             helper.make_node("MatMul", ["a", "wb"], ["b"], name="b"),
             helper.make_node("Relu", ["b"], ["rb"], name="relu"),  # passed through, not quantized itself
             helper.make_node("Add", ["a", "rb"], ["residual"], name="residual"),
             helper.make_node("Sigmoid", ["residual"], ["gate"], name="sigmoid"),
             helper.make_node("Mul", ["b", "gate"], ["gated"], name="gated"),
             helper.make_node("Add", ["gated", "bias"], ["biased"], name="biased"),  # a constant does not count
             helper.make_node("MatMul", ["biased", "wk"], ["kept"], name="kept"),
             helper.make_node("Mul", ["kept", "biased"], ["product"], name="product"),
             helper.make_node("Add", ["product", "a"], ["y"], name="after")]
    _, model = _save(tmp_path, nodes, inits)
    region = _elementwise_region(model, {"a", "b"})
    assert [n.name for n in region] == ["residual", "sigmoid", "gated", "biased"]


def test_a_biased_sparse_gemm_runs_as_one_integer_gemm(tmp_path):
    """A gather-GEMM's product and bias (``MatMul`` then ``Add``) are quantized as one ``Gemm`` with an int32
    bias, which onnxruntime runs as one ``QGemm`` (no ``QLinearMatMul`` rounding the product to uint8 before a
    ``QLinearAdd`` rounds it again); its values stay those of the float graph within int8 steps."""
    import onnxruntime as ort

    from tadp.export.quantize import quantize_int8

    rng = np.random.default_rng(5)
    inits = {"w0": rng.normal(size=(4, 16)).astype(np.float32), "b0": rng.normal(size=16).astype(np.float32),
             "w1": rng.normal(0, 0.25, size=(16, 16)).astype(np.float32),
             "b1": rng.normal(size=16).astype(np.float32), "w2": rng.normal(size=(16, 3)).astype(np.float32)}
    nodes = [helper.make_node("MatMul", ["points", "w0"], ["p0"], name="first"),
             helper.make_node("Add", ["p0", "b0"], ["s0"]), helper.make_node("Relu", ["s0"], ["r0"]),
             helper.make_node("MatMul", ["r0", "w1"], ["p1"], name="middle"),
             helper.make_node("Add", ["p1", "b1"], ["s1"]), helper.make_node("Relu", ["s1"], ["r1"]),
             helper.make_node("MatMul", ["r1", "w2"], ["y"], name="last")]
    path, _ = _save(tmp_path, nodes, inits)
    report = quantize_int8(path, tmp_path / "int8.onnx", _clouds() + [rng.normal(size=(80, 4)).astype(np.float32)])
    assert report.float32_nodes == ["first", "last"] and report.quantized_nodes == {"Gemm": 1}
    model = onnx.load(str(report.path))
    gemms = {n.name: n for n in model.graph.node if n.op_type == "Gemm"}
    assert set(gemms) == {"first", "middle"} and "Add" not in {n.op_type for n in model.graph.node}
    gemm = gemms["middle"]
    produced = {n.output[0]: n for n in model.graph.node}
    assert produced[gemm.input[1]].op_type == "DequantizeLinear" and gemms["first"].input[1] in {
        i.name for i in model.graph.initializer}  # the float-kept one keeps its float weight
    initializers = {i.name: i for i in model.graph.initializer}
    bias = produced[gemm.input[2]]
    assert bias.op_type == "DequantizeLinear" and initializers[bias.input[0]].data_type == TensorProto.INT32
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    session = ort.InferenceSession(str(report.path), options, providers=["CPUExecutionProvider"])
    optimized = {n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node}
    assert "QGemm" in optimized and not optimized & {"QLinearMatMul", "QLinearAdd", "MatMulInteger"}, optimized
    points = rng.normal(size=(64, 4)).astype(np.float32)
    reference = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"points": points})[0]
    got = session.run(None, {"points": points})[0]
    assert 0 < np.abs(got - reference).max() < 0.05 * np.abs(reference).max()
