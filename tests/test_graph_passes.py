"""The exporter's graph rewrites (``tadp.export.graph_passes``): each changes nodes, not values (the scale fold:
not beyond float rounding).

Each pass runs on a graph as ``torch.onnx.export`` writes it, and onnxruntime's outputs before and after it are
compared on several inputs, empty ones included."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from tadp.export.graph_passes import (fold_constant_reshapes, fold_scales_into_matmul_weights,
                                     matmul_bias_to_gemm, squeeze_nonzero_directly)


def exported(module: torch.nn.Module, example: torch.Tensor) -> onnx.ModelProto:
    program = torch.onnx.export(module, (example,), dynamo=True, opset_version=18, verbose=False,
                                dynamic_shapes=({0: torch.export.Dim("n", min=0)},))
    return program.model_proto


def run(model: onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {session.get_inputs()[0].name: x})


def assert_close_outputs(before: onnx.ModelProto, after: onnx.ModelProto, inputs, tolerance: float) -> list:
    """onnxruntime's outputs of ``after`` against ``before`` on each input: the same shapes, values within
    ``tolerance`` (relative and absolute). Returns the pairs ``(got, expected)`` of the last input."""
    for x in inputs:
        expected, got = run(before, x), run(after, x)
        for g, e in zip(got, expected):
            assert g.shape == e.shape
            np.testing.assert_allclose(g, e, rtol=tolerance, atol=tolerance)
    return list(zip(got, expected))


def op_count(model: onnx.ModelProto, op_type: str) -> int:
    return sum(node.op_type == op_type for node in model.graph.node)


class PositionsAndCount(torch.nn.Module):
    """``torch.nonzero(x).squeeze(1)`` as the index maps use it, with its length read as ``size(0)``."""

    def forward(self, flags):
        positions = torch.nonzero(flags).squeeze(1).int()
        return positions, torch.arange(positions.shape[0], dtype=torch.int32) * 2


class PositionsAsRows(torch.nn.Module):
    """The transposed ``[n, 1]`` is an output too: the Transpose must stay."""

    def forward(self, flags):
        rows = torch.nonzero(flags)
        return rows, rows.squeeze(1).int()


INPUTS = [np.array([0, 3, 0, 0, 1, 7], np.int32), np.zeros(5, np.int32), np.ones(4, np.int32),
          np.zeros(0, np.int32)]


def test_squeeze_nonzero_directly_drops_the_transpose_and_keeps_every_value():
    model = exported(PositionsAndCount(), torch.tensor([0, 1, 1, 0], dtype=torch.int32))
    before = onnx.ModelProto()
    before.CopyFrom(model)
    assert op_count(model, "Transpose") == 1 and op_count(model, "Shape") >= 1
    assert squeeze_nonzero_directly(model) == 1
    onnx.checker.check_model(model, full_check=True)
    assert op_count(model, "Transpose") == 0
    for x in INPUTS:
        expected = run(before, x)
        got = run(model, x)
        assert [g.shape for g in got] == [e.shape for e in expected]
        for g, e in zip(got, expected):
            np.testing.assert_array_equal(g, e)
        np.testing.assert_array_equal(got[0], np.flatnonzero(x))
    assert squeeze_nonzero_directly(model) == 0  # nothing left to rewrite


def test_squeeze_nonzero_directly_keeps_a_transpose_that_is_read_otherwise():
    model = exported(PositionsAsRows(), torch.tensor([0, 1, 1, 0], dtype=torch.int32))
    assert squeeze_nonzero_directly(model) == 0
    assert op_count(model, "Transpose") == 1
    got = run(model, INPUTS[0])
    assert got[0].shape == (3, 1)


def test_no_nonzero_transpose_is_left_in_the_exported_detector(shipped_onnx):
    """In the shipped file (and the unsimplified copy the benchmark profiles) every NonZero of the index maps
    feeds its Squeeze directly."""
    path, _ = shipped_onnx
    for file in (path, path.with_suffix(".unsimplified.onnx")):
        model = onnx.load(file, load_external_data=False)
        producer = {name: node for node in model.graph.node for name in node.output}
        transposed = [node for node in model.graph.node if node.op_type == "Transpose"
                      and node.input[0] in producer and producer[node.input[0]].op_type == "NonZero"]
        assert op_count(model, "NonZero") >= 8 and not transposed


def test_the_exported_voxelizer_reads_the_point_columns_by_one_split(shipped_onnx):
    """In both files the cloud's columns come from one Split: a Slice per column, as the exporter writes
    ``unbind(1)``, is copied element by element by onnxruntime (4 of the paper preset's 18 ms of voxelizing)."""
    path, _ = shipped_onnx
    for file in (path, path.with_suffix(".unsimplified.onnx")):
        model = onnx.load(file, load_external_data=False)
        readers = sorted(node.op_type for node in model.graph.node if "points" in node.input)
        assert readers.count("Split") == 1 and "Slice" not in readers, readers


class GemmThenAffine(torch.nn.Module):
    """A sparse conv's arithmetic as ``gather_gemm`` and ``batch_norm_rows`` export it: MatMul by a constant
    kernel, then a per-channel scale and shift; a second MatMul whose product is also an output."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.kernel = torch.nn.Parameter(torch.randn(12, 5, generator=g))
        self.scale = torch.nn.Parameter(torch.rand(5, generator=g) + 0.5)
        self.shift = torch.nn.Parameter(torch.randn(5, generator=g))
        self.other = torch.nn.Parameter(torch.randn(12, 5, generator=g))

    def forward(self, rows):
        product = rows @ self.other
        return torch.relu(rows @ self.kernel * self.scale + self.shift), product, product * self.scale


def test_fold_scales_into_matmul_weights_removes_the_mul_within_float_rounding():
    module = GemmThenAffine().eval()
    model = exported(module, torch.randn(7, 12))
    before = onnx.ModelProto()
    before.CopyFrom(model)
    muls = op_count(model, "Mul")
    assert fold_scales_into_matmul_weights(model) == 1  # the second product is read twice: left alone
    onnx.checker.check_model(model, full_check=True)
    assert op_count(model, "Mul") == muls - 1 and op_count(model, "MatMul") == 2
    kernels = {init.name: onnx.numpy_helper.to_array(init) for init in model.graph.initializer}
    folded = [kernels[n.input[1]] for n in model.graph.node if n.op_type == "MatMul" and "__scaled_by_" in n.input[1]]
    assert len(folded) == 1
    np.testing.assert_array_equal(folded[0], (module.kernel * module.scale).detach().numpy())
    rng = np.random.default_rng(1)
    for x in (rng.standard_normal((50, 12)).astype(np.float32), np.zeros((0, 12), np.float32)):
        pairs = assert_close_outputs(before, model, [x], 1e-5)
        np.testing.assert_array_equal(*pairs[1])
    assert fold_scales_into_matmul_weights(model) == 0  # nothing left to rewrite


class BiasedProducts(torch.nn.Module):
    """A sparse GEMM's product and bias on rows ``[n, 12]``; the same on a batch of rows ``[2, n, 12]`` (rank 3:
    no Gemm takes it); and a biased product that is also an output."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(2)
        self.kernel, self.second, self.batched = (torch.nn.Parameter(torch.randn(12, 5, generator=g))
                                                  for _ in range(3))
        self.bias = torch.nn.Parameter(torch.randn(5, generator=g))
        self.scale = torch.nn.Parameter(torch.rand(5, generator=g) + 0.5)
        self.row_bias = torch.nn.Parameter(torch.randn(1, 5, generator=g))
        self.other = torch.nn.Parameter(torch.randn(12, 3, generator=g))

    def forward(self, rows):
        batch = torch.stack([rows, 2 * rows])
        shared = rows @ self.other
        return (torch.relu(rows @ self.kernel + self.bias), rows @ self.second * self.scale + self.row_bias,
                batch @ self.batched + self.bias, shared + 1.0, shared)


def test_matmul_bias_to_gemm_makes_one_gemm_of_a_2d_product_and_its_bias():
    model = exported(BiasedProducts().eval(), torch.randn(7, 12))
    assert fold_scales_into_matmul_weights(model) == 1  # as the exporter leaves it: the scale in the kernel
    before = onnx.ModelProto()
    before.CopyFrom(model)
    matmuls, adds = op_count(model, "MatMul"), op_count(model, "Add")
    # The first two products (a [C] and a [1, C] bias); not the batch of rank 3, nor the product read twice.
    assert matmul_bias_to_gemm(model) == 2
    onnx.checker.check_model(model, full_check=True)
    assert (op_count(model, "Gemm"), op_count(model, "MatMul"), op_count(model, "Add")) == (2, matmuls - 2, adds - 2)
    gemms = [n for n in model.graph.node if n.op_type == "Gemm"]
    assert {n.name for n in gemms} <= {n.name for n in before.graph.node if n.op_type == "MatMul"}
    biases = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    assert all(biases[n.input[2]].shape == (5,) for n in gemms)
    rng = np.random.default_rng(3)
    assert_close_outputs(before, model, [rng.standard_normal((40, 12)).astype(np.float32),
                                         np.zeros((0, 12), np.float32)], 1e-5)
    assert matmul_bias_to_gemm(model) == 0


class SparseKernelGemm(torch.nn.Module):
    """``gather_gemm``'s arithmetic with a kernel above the exporter's folding limit (8,192 elements): the
    spconv-layout weight ``[Cout, 3, 3, 3, Cin]`` permuted and reshaped to ``[27 * Cin, Cout]`` in the graph,
    then the BatchNorm scale; and a Reshape of the input, which no pass may fold."""

    def __init__(self, cin=32, cout=16):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(torch.randn(cout, 3, 3, 3, cin, generator=g))
        self.scale = torch.nn.Parameter(torch.rand(cout, generator=g) + 0.5)

    def forward(self, rows):
        kernel = self.weight.permute(1, 2, 3, 4, 0).reshape(-1, self.weight.shape[0])
        return rows.reshape(-1, kernel.shape[0]) @ kernel * self.scale


def test_fold_constant_reshapes_makes_the_kernel_a_constant_with_the_same_values():
    module = SparseKernelGemm().eval()
    model = exported(module, torch.randn(5, 27 * 32))
    initializers = {init.name for init in model.graph.initializer}
    reshapes = [n for n in model.graph.node if n.op_type == "Reshape"]
    assert any(n.input[0] in initializers for n in reshapes), "the exporter now folds large kernels itself"
    before = onnx.ModelProto()
    before.CopyFrom(model)
    assert fold_scales_into_matmul_weights(model) == 0  # the kernel is computed, so the scale cannot fold yet
    assert fold_constant_reshapes(model) == 1
    onnx.checker.check_model(model, full_check=True)
    kernels = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    matmul = next(n for n in model.graph.node if n.op_type == "MatMul")
    expected = module.weight.detach().permute(1, 2, 3, 4, 0).reshape(27 * 32, 16).numpy()
    np.testing.assert_array_equal(kernels[matmul.input[1]], expected)
    assert op_count(model, "Reshape") == op_count(before, "Reshape") - 1  # the input's Reshape stays
    # The 5-D weight and the kernel's shape are gone, the kernel is one initializer: one fewer in all.
    assert len(model.graph.initializer) == len(before.graph.initializer) - 1
    assert all(len(init.dims) <= 2 for init in model.graph.initializer)
    rng = np.random.default_rng(2)
    for x in (rng.standard_normal((40, 27 * 32)).astype(np.float32), np.zeros((0, 27 * 32), np.float32)):
        np.testing.assert_array_equal(run(model, x)[0], run(before, x)[0])
    assert fold_scales_into_matmul_weights(model) == 1 and fold_constant_reshapes(model) == 0


def test_fold_constant_reshapes_reads_zero_and_minus_one_as_onnx_does():
    """A 0 in the shape copies the input's dimension unless ``allowzero``; -1 is inferred."""
    values = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    for shape, allowzero, expected in (([0, -1], 0, (2, 12)), ([-1, 0, 4], 0, (2, 3, 4)), ([0, 4, 6], 1, None)):
        graph = helper.make_graph(
            [helper.make_node("Reshape", ["table", "shape"], ["reshaped"], allowzero=allowzero),
             helper.make_node("Add", ["reshaped", "x"], ["y"])], "g",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, None)],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
            [numpy_helper.from_array(values, "table"), numpy_helper.from_array(np.array(shape, np.int64), "shape")])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
        if expected is None:  # allowzero with a 0 beside a non-zero element count: no valid reshape
            with pytest.raises(ValueError):
                fold_constant_reshapes(model)
            continue
        assert fold_constant_reshapes(model) == 1
        folded = numpy_helper.to_array(next(i for i in model.graph.initializer if i.name == "reshaped"))
        assert folded.shape == expected
        np.testing.assert_array_equal(folded, values.reshape(expected))


def test_every_sparse_gemm_of_the_exported_detector_has_its_scale_folded(shipped_onnx):
    """In the shipped file, and in the unsimplified copy the benchmark profiles, every sparse GEMM multiplies by
    a constant kernel and no Mul follows it: onnxruntime then fuses each with its BatchNorm shift and ReLU
    (FusedGemm), and the profile times the GEMMs the shipped file runs."""
    path, _ = shipped_onnx
    counts = []
    for file in (path, path.with_suffix(".unsimplified.onnx")):
        model = onnx.load(file, load_external_data=False)
        constants = {init.name for init in model.graph.initializer}
        readers: dict[str, list] = {}
        for node in model.graph.node:
            for name in node.input:
                readers.setdefault(name, []).append(node)
        by_rows = [node for node in model.graph.node if node.op_type == "MatMul" and node.input[0] not in constants]
        gemms = [node for node in by_rows if node.input[1] in constants]
        assert len(gemms) >= 12 and len(gemms) == len(by_rows), file.name
        assert not [g.name for g in gemms if any(r.op_type == "Mul" for r in readers.get(g.output[0], []))]
        counts.append(len(gemms))
    assert counts[0] == counts[1]
