"""The machine's GEMM throughput, measured in the same run as the model (the yardsticks of GFLOP/s and GOP/s):
float32 in torch, and int8 in onnxruntime as its int8 files run it (``MatMulInteger``: uint8 activations against
int8 weights, int32 sums, onnxruntime's own u8s8 kernels for the CPU's instruction sets)."""

from __future__ import annotations

import numpy as np

from tadp.core.timing import best_ms

__all__ = ["gemm_peak", "int8_gemm_peak", "int8_gemm_session"]


def gemm_peak(threads: int, repeat: int = 10) -> float:
    """GFLOP/s of a 2048 x 2048 x 2048 float32 matmul in torch on ``threads`` threads: the best of ``repeat``
    runs after two warm-ups. A peak is what the machine can reach, so the fastest run counts, not the median: on
    a shared host a median caught in a slow spell put the yardstick below what the neck then achieved (one run
    here measured 65 GFLOP/s, and the neck ran at 103)."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return 2 * 2048 ** 3 / (best_ms(lambda: a @ b, repeat, warmup=2) / 1e3) / 1e9


def int8_gemm_session(k: int, n: int, weights: np.ndarray | None = None, threads: int = 1, seed: int = 0):
    """An onnxruntime session of one ``MatMulInteger``: input ``a`` uint8 ``[m, k]`` (zero point 128) times the
    constant int8 ``[k, n]`` ``weights`` (zero point 0) -> int32 ``[m, n]``. Returns ``(session, weights)``.

    Random ``weights`` (when None) lie in the 7-bit range [-64, 63]: on x86 CPUs without VNNI the u8s8 kernels
    add pairs of uint8 x int8 products in int16 (``vpmaddubsw``), which saturates for full-range weights and
    large activations; with 7-bit weights no pair can, so the product is exact on every CPU."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    if weights is None:
        weights = np.random.default_rng(seed).integers(-64, 64, (k, n), dtype=np.int8)
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["a", "w", "a_zero", "w_zero"], ["y"])], "int8_gemm",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, ["m", k])],
        [helper.make_tensor_value_info("y", TensorProto.INT32, ["m", n])],
        [numpy_helper.from_array(weights, "w"), numpy_helper.from_array(np.array(128, np.uint8), "a_zero"),
         numpy_helper.from_array(np.array(0, np.int8), "w_zero")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    onnx.checker.check_model(model)
    return session, weights


def int8_gemm_peak(threads: int, repeat: int = 10, size: int = 2048) -> float:
    """GOP/s (two operations per multiply-add, as GFLOP/s counts them) of a ``size``-cubed int8 GEMM in
    onnxruntime on ``threads`` threads: the best of ``repeat`` runs after two warm-ups, as :func:`gemm_peak`."""
    session, _ = int8_gemm_session(size, size, threads=threads)
    a = np.random.default_rng(1).integers(0, 256, (size, size), dtype=np.uint8)
    return 2 * size ** 3 / (best_ms(lambda: session.run(None, {"a": a}), repeat, warmup=2) / 1e3) / 1e9
