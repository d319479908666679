"""Int8 from the float32 file: static QDQ quantization of the arithmetic, the integer plumbing left exact.

onnxruntime's quantizer inserts standard ``QuantizeLinear`` / ``DequantizeLinear`` pairs around the operators
that do the arithmetic (Conv, ConvTranspose, and MatMul or Gemm: the dense 2-D network and the sparse
gather-GEMMs, each of which it reads with its bias as one Gemm, ``graph_passes.matmul_bias_to_gemm``): int8
per-channel symmetric weights, uint8 activations whose ranges come from calibration frames. Everything else (the
voxelizer, the index maps, top-K decoding: integer and indexing ops) keeps its dtype, so the sites, neighbours
and anchors of the int8 file are exactly those of the float32 file. onnxruntime and OpenVINO both read the
result; it stays one standard-operator file, its metadata saying precision, calibration method and data.

Why uint8 activations: onnxruntime's x86 optimiser fuses DQ -> Conv -> Q into its integer ``QLinearConv`` for
uint8 activations (69 of 73 convolutions of the shipped file) but for 24 of 73 with int8 activations, the other
49 running as float convolutions between a dequantize and a quantize, slower than the float32 file.

Why 7-bit weights (``[-64, 63]``): CPUs without VNNI multiply uint8 by int8 with ``vpmaddubsw``, which adds pairs
of products in int16 and saturates for full-range weights (255 * 127 * 2 > 32,767): measured, every output of a
full-range ``MatMulInteger`` wrong there (the worst by 26 % of the largest sum). With 7-bit weights the pairs
fit, so the file computes the same integers on every CPU (``bench.peak.int8_gemm_session``'s test).

Calibration uses generated scans (seeds of their own, far from the training and validation seeds) and, where
given, the real adaptation frames, all cropped to the camera's field of view as the model sees them in training;
never the real test frames.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto

from tadp.core.precision import canonical_precision

from .graph_passes import matmul_bias_to_gemm
from .onnx_export import STANDARD_DOMAINS, ExportError, file_sha256, save_checked

__all__ = ["CALIBRATION_SEED", "CALIBRATION_METHODS", "DEFAULT_METHOD", "MAX_SPREAD", "QUANTIZED_OPS", "SCOPES",
           "QuantizeReport", "activation_ranges", "calibration_clouds", "calibration_record", "float_kept_nodes",
           "quantize_int8", "range_spread", "real_calibration_clouds"]

CALIBRATION_SEED = 500_000  # training uses seeds 0.., validation 100000..; calibration its own range
QUANTIZED_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")
# What int8 covers: "all", every Conv, ConvTranspose, MatMul and Gemm but the float-kept ones (float_kept_nodes);
# "sparse", the sparse backbone's gather-GEMMs only. The quantizer sees each sparse GEMM and its bias as one Gemm
# (matmul_bias_to_gemm).
SCOPES = {"all": QUANTIZED_OPS, "sparse": ("MatMul", "Gemm")}
# Activation ranges over the calibration frames: "minmax", the extremes of all of them; "moving-average", the
# mean of each frame's extremes; "percentile", the 99.999th percentile of |x| pooled over the frames; "entropy",
# the clipping that keeps the int8 histogram closest (KL divergence) to the float one.
CALIBRATION_METHODS = ("minmax", "moving-average", "percentile", "entropy")
DEFAULT_METHOD = "entropy"  # the most accurate of the four on the shipped model (docs/runtimes.md)
# A node stays float when its input's loudness varies over the calibration frames by more than this factor
# (range_spread): one per-tensor scale fitted to the loud frames then leaves the quiet ones under 3.5 bits of 8.
# Measured on the shipped model: TFRA's inputs vary 1.0-12x, MSFA's and the head's 39-3,600x.
MAX_SPREAD = 25.0


@dataclass
class QuantizeReport:
    path: Path
    size_bytes: int
    quantized_nodes: dict[str, int]
    metadata: dict[str, str]
    float32_nodes: list[str]

    def summary(self) -> str:
        nodes = ", ".join(f"{k} {v}" for k, v in sorted(self.quantized_nodes.items()))
        return (f"wrote {self.path} ({self.size_bytes / 1e6:.1f} MB, int8 QDQ); quantized: {nodes}; "
                f"kept in float32: {len(self.float32_nodes)} ({', '.join(self.float32_nodes)})")


def calibration_clouds(frames: int = 32, seed: int = CALIBRATION_SEED) -> list[np.ndarray]:
    """``frames`` generated scans ``[N, 4]`` (x, y, z, reflectance), cropped to the camera's field of view as the
    training frames are. Uncropped scans were measured to wreck int8: one frame's points beside the camera view
    (never seen in training) drove a head input to +-1,900 against +-7 to +-30 on the others, so its min-max
    range made every ordinary activation quantize to zero (0 of 64 boxes kept, against 64 of 64 when cropped)."""
    from tadp.core.kitti import fov_mask
    from tadp.models.training.synth import KITTI_CALIBRATION, generate_frame

    clouds = [generate_frame(seed + i)[0] for i in range(frames)]
    return [c[fov_mask(c, KITTI_CALIBRATION)] for c in clouds]


def real_calibration_clouds(root: str | Path) -> tuple[list[np.ndarray], list[str]]:
    """The velodyne frames of the KITTI-layout folder ``root`` (``velodyne/``, ``calib/``), each cropped to its
    own camera's field of view: ``(clouds, frame ids)``."""
    from tadp.core.kitti import Calibration, fov_mask, read_points

    root = Path(root)
    ids = sorted(p.stem for p in (root / "velodyne").glob("*.bin"))
    if not ids:
        raise ValueError(f"{root}: no velodyne/*.bin frames to calibrate on")
    clouds = []
    for frame in ids:
        points = read_points(root / "velodyne" / f"{frame}.bin")
        clouds.append(points[fov_mask(points, Calibration.from_file(root / "calib" / f"{frame}.txt"))])
    return clouds, ids


def calibration_record(frames: int, seed: int = CALIBRATION_SEED, real: str | Path | None = None,
                       real_frames: list[str] | None = None) -> dict:
    """What the metadata says about :func:`calibration_clouds` ``(frames, seed)`` and the real frames."""
    record = {"source": "tadp synth, camera field of view (generated scans; never the real test frames)",
              "seeds": [seed, seed + frames - 1], "frames": frames}
    if real is not None:
        record.update({"source": record["source"] + " + real adaptation frames, camera field of view",
                       "real": {"dir": Path(real).name, "frames": list(real_frames or [])},
                       "frames": frames + len(real_frames or [])})
    return record


class _Frames:
    """onnxruntime's ``CalibrationDataReader`` protocol over a list of clouds."""

    def __init__(self, clouds: list[np.ndarray]):
        self._clouds = iter(clouds)

    def get_next(self):
        cloud = next(self._clouds, None)
        return None if cloud is None else {"points": np.ascontiguousarray(cloud, dtype=np.float32)}

    def rewind(self):  # some onnxruntime versions call it; one pass is all calibration needs
        pass


def activation_ranges(fp32_path: str | Path, clouds: list[np.ndarray], method: str = DEFAULT_METHOD,
                      operators=QUANTIZED_OPS) -> tuple[dict[str, tuple[float, float]], dict[str, list[float]]]:
    """Calibrate the inputs and outputs of ``operators`` over ``clouds`` with onnxruntime's calibrators, one frame
    per pass (a point-cloud graph's tensors change shape from frame to frame, which its histogram calibrators
    cannot stack). Returns ``(ranges {tensor: (rmin, rmax)}, frame_maxima {tensor: [largest |x| per frame]})``."""
    from onnxruntime.quantization import CalibrationMethod, create_calibrator

    if method not in CALIBRATION_METHODS:
        raise ValueError(f"calibration method must be one of {CALIBRATION_METHODS}, got {method!r}")
    histogram = {"percentile": CalibrationMethod.Percentile, "entropy": CalibrationMethod.Entropy}
    # onnxruntime's histogram calibrators print their progress to stdout, which is the CLI's.
    with tempfile.TemporaryDirectory() as scratch, contextlib.redirect_stdout(io.StringIO()):
        calibrator = create_calibrator(str(fp32_path), list(operators), str(Path(scratch) / "augmented.onnx"),
                                       calibrate_method=histogram.get(method, CalibrationMethod.MinMax),
                                       extra_options={"symmetric": False} if method == "entropy" else {})
        calibrator.set_execution_providers(["CPUExecutionProvider"])
        extremes: dict[str, list[tuple[float, float]]] = {}
        for cloud in clouds:
            if method in histogram:
                frame = _collect_histograms(calibrator, cloud)
            else:
                calibrator.collect_data(_Frames([cloud]))
                frame = {name: (float(np.min(data.range_value[0])), float(np.max(data.range_value[1])))
                         for name, data in calibrator.compute_data().data.items()}
                calibrator.calibrate_tensors_range = None
            for name, extreme in frame.items():
                extremes.setdefault(name, []).append(extreme)
        if method in histogram:
            ranges = {name: (float(np.min(data.range_value[0])), float(np.max(data.range_value[1])))
                      for name, data in calibrator.compute_data().data.items()}
    if method == "minmax":
        ranges = {n: (min(lo for lo, _ in v), max(hi for _, hi in v)) for n, v in extremes.items()}
    elif method == "moving-average":
        ranges = {n: (float(np.mean([lo for lo, _ in v])), float(np.mean([hi for _, hi in v])))
                  for n, v in extremes.items()}
    maxima = {n: [max(abs(lo), abs(hi)) for lo, hi in v] for n, v in extremes.items()}
    return ranges, maxima


def _collect_histograms(calibrator, cloud: np.ndarray) -> dict[str, tuple[float, float]]:
    """One frame into an onnxruntime histogram calibrator, its empty tensors left out (a quiet frame can leave a
    sparse level or the top-K sampling empty, which its collector cannot reduce). Returns the frame's
    ``{tensor: (min, max)}``, which the spread rule reads."""
    from onnxruntime.quantization.calibrate import HistogramCollector

    names = [output.name for output in calibrator.infer_session.get_outputs()]
    values = calibrator.infer_session.run(None, {"points": np.ascontiguousarray(cloud, dtype=np.float32)})
    frame = {name: [value] for name, value in zip(names, values)
             if name in calibrator.tensors_to_calibrate and value.size}
    if calibrator.collector is None:
        calibrator.collector = HistogramCollector(
            method=calibrator.method, symmetric=calibrator.symmetric, num_bins=calibrator.num_bins,
            num_quantized_bins=calibrator.num_quantized_bins, percentile=calibrator.percentile,
            scenario=calibrator.scenario)
    calibrator.collector.collect(frame)
    return {name: (float(value[0].min()), float(value[0].max())) for name, value in frame.items()}


def _producers_and_consumers(model: onnx.ModelProto) -> tuple[dict, dict[str, list]]:
    """``({tensor: the node writing it}, {tensor: the nodes reading it})``."""
    producer = {out: node for node in model.graph.node for out in node.output}
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return producer, consumers


def range_spread(frame_maxima: list[float]) -> float:
    """How far a tensor's loudness varies over the frames: the 90th over the 10th percentile of its nonzero
    per-frame ``max |x|`` (1 for a tensor that is zero or seen once). Percentiles, not the extremes, so that one
    empty-looking frame more or less does not move it."""
    nonzero = np.array([m for m in frame_maxima if m > 0])
    return float(np.quantile(nonzero, 0.9) / np.quantile(nonzero, 0.1)) if len(nonzero) > 1 else 1.0


def float_kept_nodes(model: onnx.ModelProto, first: bool = True, last: bool = True,
                     frame_maxima: dict[str, list[float]] | None = None, max_spread: float = MAX_SPREAD) -> list[str]:
    """Arithmetic nodes left in float32: with ``first``, those that read the raw point features (the first
    sparse convolution: metric coordinates over 70 m and a reflectance in [0, 1] share one int8 scale, 0.55 m
    a step); with ``last``, those whose output reaches no further arithmetic (the head's output convolutions:
    scores, residuals and direction logits, where an int8 step moves a box or flips a score over the
    threshold); with ``frame_maxima`` (:func:`activation_ranges`), those whose input's ``max |x|`` varies over
    the calibration frames by more than ``max_spread`` (:func:`range_spread`). In the shipped model that is
    MSFA's scale mapping and the head behind it: ``P(x_n) * B(C(x_m))`` multiplies two activations, so its range
    goes with the square of the scene's, +-4 on a quiet frame and +-25,000 on a busy one."""
    _, consumers = _producers_and_consumers(model)
    arithmetic = [n for n in model.graph.node if n.op_type in QUANTIZED_OPS]
    # Values flow on through float tensors only: the scores' top-K picks the locations where TADH's deformable
    # convolutions are sampled (``HeadMaps.deferred``), but those are indices, not arithmetic on the scores.
    inferred = onnx.shape_inference.infer_shapes(model, data_prop=False).graph
    integer = {v.name for v in (*inferred.value_info, *inferred.output)
               if v.type.tensor_type.elem_type not in (0, TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.BFLOAT16,
                                                        TensorProto.DOUBLE)}

    def reaches_arithmetic(node) -> bool:
        frontier, seen = [name for name in node.output if name not in integer], set()
        while frontier:
            for user in consumers.get(frontier.pop(), []):
                if user.op_type in QUANTIZED_OPS:
                    return True
                if id(user) not in seen:
                    seen.add(id(user))
                    frontier.extend(name for name in user.output if name not in integer)
        return False

    kept = []
    if first:
        # Topological order: the first arithmetic node met from the graph input reads the point features.
        kept += [n.name for n in arithmetic[:1]]
    if last:
        kept += [n.name for n in arithmetic if not reaches_arithmetic(n) and n.name not in kept]
    if frame_maxima is not None:
        kept += [n.name for n in arithmetic if n.name not in kept
                 and range_spread(frame_maxima.get(n.input[0], [])) > max_spread]
    return kept


def quantize_int8(fp32_path: str | Path, out_path: str | Path, clouds: list[np.ndarray] | None = None, *,
                  method: str = DEFAULT_METHOD, calibration: dict | None = None, keep_first: bool = True,
                  keep_last: bool = True, scope: str = "all", max_spread: float = MAX_SPREAD,
                  elementwise: bool = True) -> QuantizeReport:
    """Quantize the ``tadp export`` file ``fp32_path`` to ``out_path``.

    ``clouds``: calibration inputs (default: :func:`calibration_clouds`); ``method``: one of
    :data:`CALIBRATION_METHODS`; ``calibration``: what to record about the clouds in the metadata;
    ``keep_first`` / ``keep_last`` / ``max_spread``: see :func:`float_kept_nodes`; ``scope``: see :data:`SCOPES`.
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    if clouds is None:
        clouds = calibration_clouds()
        calibration = calibration_record(len(clouds))
    if scope not in SCOPES:
        raise ValueError(f"int8 scope must be one of {sorted(SCOPES)}, got {scope!r}")
    operators = SCOPES[scope]
    source = onnx.load(str(fp32_path))
    props = {p.key: p.value for p in source.metadata_props}
    if canonical_precision(props.get("tadp.precision", "f32")) != "f32":
        raise ExportError(f"{fp32_path} is already {props['tadp.precision']}; quantize the float32 export")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        # The float graph the quantizer reads: the float32 file with each sparse GEMM and its bias one Gemm.
        matmul_bias_to_gemm(source)
        fused = Path(scratch) / "float32.onnx"
        onnx.save(source, str(fused))
        ranges, maxima = activation_ranges(fused, clouds, method)
        kept = float_kept_nodes(source, keep_first, keep_last, maxima if scope == "all" else None, max_spread)
        arithmetic = [n for n in source.graph.node if n.op_type in operators and n.name not in kept]
        movement = _movement_into(source, arithmetic)
        if elementwise:
            movement += _elementwise_region(source, {n.name for n in arithmetic + movement})
        overrides = {name: [{"rmin": np.float32(min(lo, 0.0)), "rmax": np.float32(max(hi, 0.0))}]
                     for name, (lo, hi) in ranges.items()}
        staged = Path(scratch) / "int8.onnx"
        # The ranges come from activation_ranges (overrides); the quantizer's own pass over one frame only
        # lists the tensors.
        quantize_static(
            str(fused), str(staged), _Frames(clouds[:1]), quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(operators) + sorted({n.op_type for n in movement}),
            nodes_to_quantize=[n.name for n in arithmetic + movement], per_channel=True, reduce_range=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
            nodes_to_exclude=kept,
            extra_options={"WeightSymmetric": True, "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1, "Gemm": 1},
                           "TensorQuantOverrides": overrides},
        )
        model = onnx.load(str(staged))
    domains = {node.domain for node in model.graph.node}
    if not domains <= STANDARD_DOMAINS:
        raise ExportError(f"quantization left non-standard operator domains: {sorted(domains - STANDARD_DOMAINS)}")
    quantized = _quantized_consumers(model)
    if not quantized:
        raise ExportError("quantization changed no operator "
                          "(no Conv, ConvTranspose, MatMul or Gemm with a float input)")
    record = {**(calibration or {"frames": len(clouds)}), "method": method, "activations": "uint8 per-tensor",
              "weights": "int8 per-channel symmetric, 7-bit", "scope": scope, "operators": list(operators),
              "max_spread": max_spread, "float32_nodes": kept}
    props.update({"tadp.precision": "int8", "tadp.calibration": json.dumps(record),
                  "tadp.float32_sha256": file_sha256(fp32_path)})
    model.producer_name = source.producer_name
    model.producer_version = source.producer_version
    save_checked(model, out_path, props)
    return QuantizeReport(out_path, out_path.stat().st_size, quantized, props, kept)


# Data movement that onnxruntime runs on uint8 between a dequantize and a quantize of the same scale: quantized,
# the sparse convolutions' gathers move a quarter of the bytes and quantize N x C features instead of N x 27 x C.
_MOVEMENT_OPS = ("Gather", "Reshape", "Concat")


def _movement_into(model: onnx.ModelProto, quantized: list) -> list:
    """The chains of :data:`_MOVEMENT_OPS` nodes whose float output only feeds ``quantized`` nodes' activation
    (input 0) or further such chains: the sparse convolutions' ``Concat (zero row) -> Gather -> Reshape``."""
    producer, consumers = _producers_and_consumers(model)
    chosen: dict[str, onnx.NodeProto] = {}
    frontier = [node.input[0] for node in quantized]
    targets = {id(node) for node in quantized}
    while frontier:
        node = producer.get(frontier.pop())
        if node is None or node.op_type not in _MOVEMENT_OPS or node.name in chosen:
            continue
        users = consumers.get(node.output[0], [])
        if all(id(u) in targets or u.name in chosen for u in users) and users:
            chosen[node.name] = node
            targets.add(id(node))
            frontier.append(node.input[0])
    return list(chosen.values())


# Element-wise operators that onnxruntime runs on uint8 (QLinearAdd, QLinearMul, QLinearConcat, QLinearSigmoid,
# uint8 Resize) when they sit between quantized convolutions: quantized, the chain stays in uint8 and NHWC instead
# of dequantizing, transposing back to NCHW and quantizing again. Not AveragePool: onnxruntime's
# QLinearAveragePool took 91 ms of the paper preset's 360 where the float pooling takes a few.
_ELEMENTWISE_OPS = ("Add", "Mul", "Concat", "Resize", "Sigmoid")
# Passed through but not quantized themselves (the quantizer would drop them into the range of the Q after them;
# onnxruntime fuses a Relu between a convolution and its Q at load time anyway, and the file keeps its operators).
_TRANSPARENT_OPS = ("Relu",)


def _elementwise_region(model: onnx.ModelProto, quantized: set[str]) -> list:
    """The :data:`_ELEMENTWISE_OPS` nodes every float input of which comes from a ``quantized`` node or from such
    a node before it (in topological order), constants aside: TFRA's residual sums and self-calibration gates.
    A node reading a float-kept one (MSFA's product of two activations) is not among them."""
    producer, _ = _producers_and_consumers(model)
    constants = {i.name for i in model.graph.initializer}
    constants |= {out for node in model.graph.node if node.op_type == "Constant" for out in node.output}
    inside = set(quantized)
    region = []
    for node in model.graph.node:
        if node.op_type not in _ELEMENTWISE_OPS + _TRANSPARENT_OPS:
            continue
        sources = [producer.get(name) for name in node.input if name and name not in constants]
        if sources and all(src is not None and src.name in inside for src in sources):
            inside.add(node.name)
            if node.op_type in _ELEMENTWISE_OPS:
                region.append(node)
    return region


def _quantized_consumers(model: onnx.ModelProto) -> dict[str, int]:
    """Operators of :data:`QUANTIZED_OPS` whose weights are int8 (read through a ``DequantizeLinear``), by type.
    (A float32-kept node may still read a dequantized activation that a quantized neighbour shares.)"""
    dequantized = {node.output[0] for node in model.graph.node if node.op_type == "DequantizeLinear"}
    counts: dict[str, int] = {}
    for node in model.graph.node:
        if node.op_type in QUANTIZED_OPS and len(node.input) > 1 and node.input[1] in dequantized:
            counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts

