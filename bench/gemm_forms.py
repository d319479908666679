"""Two ONNX forms of one sparse convolution's arithmetic, given its index map, timed in onnxruntime.

* **all taps**: the exported form (``gather_gemm``): one Gather of every (site, tap) row, zero rows included,
  and one MatMul ``[M, K * Cin] @ [K * Cin, Cout]``.
* **per tap**: only the real pairs: for each tap, NonZero of its present neighbours, Gather of those rows,
  MatMul with that tap's ``[Cin, Cout]`` weight, ScatterND(add) into the output.

The second multiplies no zero rows; whether that wins is what :func:`time_forms` measures (onnxruntime's
ScatterND accumulates sequentially). Both outputs are returned so the caller can check they agree."""

from __future__ import annotations

import numpy as np
from onnx import TensorProto, helper, numpy_helper

from tadp.core.timing import median_ms

__all__ = ["all_taps_graph", "per_tap_graph", "time_forms"]


def _io() -> tuple[list, list]:
    inputs = [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["rows", "cin"]),
              helper.make_tensor_value_info("neighbors", TensorProto.INT32, ["sites", "taps"])]
    return inputs, [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["sites", "cout"])]


def _model(nodes, initializers, name):
    inputs, outputs = _io()
    graph = helper.make_graph(nodes, name, inputs, outputs, initializers)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def all_taps_graph(weight: np.ndarray) -> bytes:
    """``weight [K, Cin, Cout]``; inputs: features padded with a zero row ``[N + 1, Cin]``, neighbors ``[M, K]``
    (``N`` where absent)."""
    taps, cin, cout = weight.shape
    nodes = [helper.make_node("Reshape", ["neighbors", "flat_shape"], ["flat"]),
             helper.make_node("Gather", ["features", "flat"], ["rows"], axis=0),
             helper.make_node("Reshape", ["rows", "columns_shape"], ["columns"]),
             helper.make_node("MatMul", ["columns", "kernel"], ["out"])]
    inits = [numpy_helper.from_array(np.array([-1], np.int64), "flat_shape"),
             numpy_helper.from_array(np.array([-1, taps * cin], np.int64), "columns_shape"),
             numpy_helper.from_array(weight.reshape(taps * cin, cout).astype(np.float32), "kernel")]
    return _model(nodes, inits, "all_taps")


def per_tap_graph(weight: np.ndarray, num_rows: int) -> bytes:
    """The same inputs as :func:`all_taps_graph`; ``num_rows``: N, the marker of an absent neighbour."""
    taps, cin, cout = weight.shape
    nodes = [helper.make_node("Transpose", ["neighbors"], ["by_tap"], perm=[1, 0]),
             helper.make_node("Shape", ["neighbors"], ["shape"], end=1),
             helper.make_node("Concat", ["shape", "cout"], ["out_shape"], axis=0),
             helper.make_node("ConstantOfShape", ["out_shape"], ["acc_0"],
                              value=numpy_helper.from_array(np.zeros(1, np.float32))),
             helper.make_node("Split", ["by_tap"], [f"tap_{k}" for k in range(taps)], axis=0, num_outputs=taps)]
    inits = [numpy_helper.from_array(np.array([cout], np.int64), "cout"),
             numpy_helper.from_array(np.array([0], np.int64), "axis_0"),
             numpy_helper.from_array(np.array(num_rows, np.int32), "absent")]
    for k in range(taps):
        inits.append(numpy_helper.from_array(weight[k].astype(np.float32), f"w_{k}"))
        nodes += [helper.make_node("Squeeze", [f"tap_{k}", "axis_0"], [f"rows_{k}"]),
                  helper.make_node("Less", [f"rows_{k}", "absent"], [f"present_{k}"]),
                  helper.make_node("NonZero", [f"present_{k}"], [f"sites_{k}"]),  # [1, P]
                  helper.make_node("Transpose", [f"sites_{k}"], [f"at_{k}"], perm=[1, 0]),  # [P, 1]
                  helper.make_node("Squeeze", [f"sites_{k}", "axis_0"], [f"site_list_{k}"]),
                  helper.make_node("Gather", [f"rows_{k}", f"site_list_{k}"], [f"source_{k}"], axis=0),
                  helper.make_node("Gather", ["features", f"source_{k}"], [f"x_{k}"], axis=0),
                  helper.make_node("MatMul", [f"x_{k}", f"w_{k}"], [f"y_{k}"]),
                  helper.make_node("ScatterND", [f"acc_{k}", f"at_{k}", f"y_{k}"],
                                   ["out" if k == taps - 1 else f"acc_{k + 1}"], reduction="add")]
    return _model(nodes, inits, "per_tap")


def time_forms(features: np.ndarray, neighbors: np.ndarray, weight: np.ndarray, threads: int,
               repeat: int) -> dict:
    """Runs in a process that does no torch compute. ``features [N, Cin]``, ``neighbors [M, K]``, ``weight
    [K, Cin, Cout]``. Returns each form's median ms and their largest absolute difference."""
    from tadp.runtime.session import create_session

    padded = np.concatenate([features, np.zeros((1, features.shape[1]), np.float32)]).astype(np.float32)
    feeds = {"features": padded, "neighbors": neighbors.astype(np.int32)}
    out, ms = {}, {}
    for name, model in (("all taps", all_taps_graph(weight)), ("per tap", per_tap_graph(weight, len(features)))):
        session = create_session(model, threads)
        out[name] = session.run(None, feeds)[0]
        ms[name] = median_ms(lambda: session.run(None, feeds), repeat)
    return {"ms": ms, "max_abs_diff": float(np.abs(out["all taps"] - out["per tap"]).max(initial=0.0)),
            "real_pairs": int((neighbors < len(features)).sum()), "all_pairs": int(neighbors.size)}
