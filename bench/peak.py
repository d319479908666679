"""The machine's GEMM throughput, measured in the same run as the model (the yardsticks of GFLOP/s and GOP/s):
float32 in torch, onnxruntime and OpenVINO, and int8 in onnxruntime (``MatMulInteger``: uint8 activations against
int8 weights, int32 sums, onnxruntime's own u8s8 kernels for the CPU's instruction sets) and OpenVINO; in each
precision the best library counts."""

from __future__ import annotations

import numpy as np

from tadp.core.timing import best_ms

__all__ = ["PEAK_SIZES", "gemm_peak", "gemm_peaks", "int8_gemm_peak", "int8_gemm_peaks", "int8_gemm_session"]


# The GEMM sizes a peak is measured at, the fastest counting: on a shared host a 2048-cubed matmul (48 MB of
# operands) streams from memory its neighbours also use, and one run's 2048 yardstick (276 GFLOP/s) sat below what
# OpenVINO's convolutions then ran at (330); the same library's 512-cubed matmul, its operands in cache, reached 365.
PEAK_SIZES = (512, 1024, 2048)


def gemm_peaks(threads: int, repeat: int = 10, sizes: tuple[int, ...] = PEAK_SIZES) -> dict[str, float]:
    """GFLOP/s of a float32 matmul (``size`` cubed, for each of ``sizes``) on ``threads`` threads in each library
    that runs this project's float arithmetic: torch, onnxruntime, and OpenVINO where it is installed; each library's
    best of ``repeat`` runs after two warm-ups, at its best size. A peak is what the machine can reach, so the
    fastest run counts, not the median: on a shared host a median caught in a slow spell put the yardstick below
    what the neck then achieved (one run here measured 65 GFLOP/s, and the neck ran at 103). Several libraries,
    because one alone can miss the machine's peak by half: on an AVX-512 AMD EPYC torch's matmul reached 179
    GFLOP/s, onnxruntime's 313, OpenVINO's 383."""
    import torch

    from tadp.runtime.openvino_backend import openvino_available
    from tadp.runtime.session import create_session

    torch.set_num_threads(threads)

    def timings(size: int) -> dict[str, float]:
        a, b = torch.randn(size, size), torch.randn(size, size)
        model, feed = _float_gemm_graph(size)
        session = create_session(model.SerializeToString(), threads)
        ms = {"torch": best_ms(lambda: a @ b, repeat, warmup=2),
              "onnxruntime": best_ms(lambda: session.run(None, feed), repeat, warmup=2)}
        if openvino_available():
            ms["openvino"] = _openvino_best_ms(model, feed["a"], threads, repeat)
        return ms

    return _fastest_rates(sizes, timings)


def _fastest_rates(sizes: tuple[int, ...], timings) -> dict[str, float]:
    """Each library's best rate (G operations per second, two per multiply-add) over square products of ``sizes``;
    ``timings(size)`` gives each library's fastest ms at that size."""
    peaks: dict[str, float] = {}
    for size in sizes:
        for library, ms in timings(size).items():
            peaks[library] = max(peaks.get(library, 0.0), 2 * size ** 3 / (ms / 1e3) / 1e9)
    return peaks


def _openvino_best_ms(model, x: np.ndarray, threads: int, repeat: int) -> float:
    """The fastest of ``repeat`` OpenVINO runs (f32 inference precision, after two warm-ups) of the one-input
    ONNX ``model`` on ``x``."""
    import openvino as ov

    core = ov.Core()
    compiled = core.compile_model(core.read_model(model.SerializeToString(), b""), "CPU",
                                  {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    return best_ms(lambda: request.infer({0: x}), repeat, warmup=2)


def gemm_peak(threads: int, repeat: int = 10, sizes: tuple[int, ...] = PEAK_SIZES) -> float:
    """The best of :func:`gemm_peaks`: the machine's float32 GEMM peak, GFLOP/s."""
    return max(gemm_peaks(threads, repeat, sizes).values())


def _float_gemm_graph(size: int):
    """One ``MatMul`` of an input ``a [m, size]`` by a constant ``[size, size]`` float32, and a feed for it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    weights = rng.standard_normal((size, size)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "w"], ["y"])], "float_gemm",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, ["m", size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", size])], [numpy_helper.from_array(weights, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    onnx.checker.check_model(model)
    return model, {"a": rng.standard_normal((size, size)).astype(np.float32)}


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


def int8_gemm_peaks(threads: int, repeat: int = 10, sizes: tuple[int, ...] = PEAK_SIZES) -> dict[str, float]:
    """GOP/s (two operations per multiply-add, as GFLOP/s counts them) of an int8 GEMM (``size`` cubed, for each of
    ``sizes``) on ``threads`` threads, each library's best of ``repeat`` runs after two warm-ups at its best size,
    as :func:`gemm_peaks`: onnxruntime's ``MatMulInteger`` (:func:`int8_gemm_session`), and where installed
    OpenVINO's int8 kernel as it runs the int8 files, a ``MatMul`` between a quantize-dequantize of the float input
    and dequantized 7-bit weights."""
    from tadp.runtime.openvino_backend import openvino_available

    def timings(size: int) -> dict[str, float]:
        session, weights = int8_gemm_session(size, size, threads=threads)
        a = np.random.default_rng(1).integers(0, 256, (size, size), dtype=np.uint8)
        ms = {"onnxruntime": best_ms(lambda: session.run(None, {"a": a}), repeat, warmup=2)}
        if openvino_available():
            x = np.random.default_rng(2).uniform(-6, 6, (size, size)).astype(np.float32)
            ms["openvino"] = _openvino_best_ms(_qdq_gemm_graph(weights), x, threads, repeat)
        return ms

    return _fastest_rates(sizes, timings)


def int8_gemm_peak(threads: int, repeat: int = 10, sizes: tuple[int, ...] = PEAK_SIZES) -> float:
    """The best of :func:`int8_gemm_peaks`: the machine's int8 GEMM peak, GOP/s."""
    return max(int8_gemm_peaks(threads, repeat, sizes).values())


def _qdq_gemm_graph(weights: np.ndarray):
    """``y = DQ(Q(a)) @ DQ(weights)``: a float input ``a [m, k]`` quantized to uint8 (scale 0.05, zero point 128)
    against the int8 ``weights [k, n]`` (scale 0.01), the form the int8 files' arithmetic takes."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    k, n = weights.shape
    constants = [numpy_helper.from_array(weights, "w"), numpy_helper.from_array(np.array(0.05, np.float32), "sa"),
                 numpy_helper.from_array(np.array(128, np.uint8), "za"),
                 numpy_helper.from_array(np.array(0.01, np.float32), "sw"),
                 numpy_helper.from_array(np.array(0, np.int8), "zw")]
    nodes = [helper.make_node("QuantizeLinear", ["a", "sa", "za"], ["aq"]),
             helper.make_node("DequantizeLinear", ["aq", "sa", "za"], ["ad"]),
             helper.make_node("DequantizeLinear", ["w", "sw", "zw"], ["wd"]),
             helper.make_node("MatMul", ["ad", "wd"], ["y"])]
    graph = helper.make_graph(nodes, "qdq_gemm", [helper.make_tensor_value_info("a", TensorProto.FLOAT, ["m", k])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", n])], constants)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    onnx.checker.check_model(model)
    return model
