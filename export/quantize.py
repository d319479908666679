"""Int8 from the float32 file: static QDQ quantization of the arithmetic, the integer plumbing left exact.

onnxruntime's quantizer inserts standard ``QuantizeLinear`` / ``DequantizeLinear`` pairs around the operators
that do the arithmetic (Conv, ConvTranspose, MatMul: the dense 2-D network and the sparse gather-GEMMs), with
per-channel symmetric int8 weights and int8 activations whose ranges come from calibration frames. Everything
else (the voxelizer, the index maps, top-K decoding: integer and indexing ops) keeps its dtype, so the sites,
neighbours and anchors of the int8 file are exactly those of the float32 file. onnxruntime and OpenVINO both read
the result; it stays one standard-operator file, its metadata saying precision and calibration set.

Calibration uses generated scans (``tadp synth`` seeds far from the training and validation seeds): the real
KITTI frames are the test set and never tune anything.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto

from tadp.core.precision import canonical_precision

from .onnx_export import STANDARD_DOMAINS, ExportError, file_sha256, save_checked

__all__ = ["CALIBRATION_SEED", "CALIBRATION_METHODS", "QUANTIZED_OPS", "SCOPES", "calibration_record", "QuantizeReport", "calibration_clouds", "float_kept_nodes",
           "quantize_int8"]

CALIBRATION_SEED = 500_000  # training uses seeds 0.., validation 100000..; calibration its own range
QUANTIZED_OPS = ("Conv", "ConvTranspose", "MatMul")
# What int8 covers: "sparse", the sparse backbone's gather-GEMMs (MatMul), whose activations stay within a few
# hundred; "all", the dense 2-D network too. The shipped checkpoint's neck and head reach +-175,000 on some frames
# against +-20 on others (p99.9 up to 12,000), which one per-tensor int8 scale cannot hold: measured 1 of 1,722
# validation boxes kept with "all", 127 of 128 with "sparse".
SCOPES = {"sparse": ("MatMul",), "all": QUANTIZED_OPS}
CALIBRATION_METHODS = ("moving-average", "minmax")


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


def calibration_record(frames: int, seed: int = CALIBRATION_SEED) -> dict:
    """What the metadata says about :func:`calibration_clouds` ``(frames, seed)``."""
    return {"source": "tadp synth, camera field of view (generated scans; never the real test frames)",
            "seeds": [seed, seed + frames - 1], "frames": frames}


class _Frames:
    """onnxruntime's ``CalibrationDataReader`` protocol over a list of clouds."""

    def __init__(self, clouds: list[np.ndarray]):
        self._clouds = iter(clouds)

    def get_next(self):
        cloud = next(self._clouds, None)
        return None if cloud is None else {"points": np.ascontiguousarray(cloud, dtype=np.float32)}

    def rewind(self):  # some onnxruntime versions call it; one pass is all calibration needs
        pass


def float_kept_nodes(model: onnx.ModelProto, first: bool = True, last: bool = True) -> list[str]:
    """Arithmetic nodes left in float32: with ``first``, those that read the raw point features (the first
    sparse convolution: metric coordinates over 70 m and a reflectance in [0, 1] share one int8 scale, 0.55 m
    a step); with ``last``, those whose output reaches no further arithmetic (the head's output convolutions:
    scores, residuals and direction logits, where an int8 step moves a box or flips a score over the
    threshold)."""
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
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
    return kept


def quantize_int8(fp32_path: str | Path, out_path: str | Path, clouds: list[np.ndarray] | None = None, *,
                  method: str = "moving-average", calibration: dict | None = None, keep_first: bool = True,
                  keep_last: bool = True, scope: str = "sparse") -> QuantizeReport:
    """Quantize the ``tadp export`` file ``fp32_path`` to ``out_path``.

    ``clouds``: calibration inputs (default: :func:`calibration_clouds`); ``method``: activation ranges from
    ``moving-average`` min / max over the calibration frames (an outlier frame moves them by 1 %) or the plain
    ``minmax`` over all of them (onnxruntime's histogram methods need equal shapes across frames, which a
    point-cloud graph never has); ``calibration``: what to record about the clouds in the metadata;
    ``keep_first`` / ``keep_last``: see :func:`float_kept_nodes`; ``scope``: see :data:`SCOPES`.
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    fp32_path, out_path = Path(fp32_path), Path(out_path)
    if clouds is None:
        clouds = calibration_clouds()
        calibration = calibration_record(len(clouds))
    if scope not in SCOPES:
        raise ValueError(f"int8 scope must be one of {sorted(SCOPES)}, got {scope!r}")
    operators = SCOPES[scope]
    if method not in CALIBRATION_METHODS:
        raise ValueError(f"calibration method must be one of {CALIBRATION_METHODS}, got {method!r}")
    averaging = {"CalibMovingAverage": True, "CalibMovingAverageConstant": 0.01} if method == "moving-average" else {}
    source = onnx.load(str(fp32_path))
    props = {p.key: p.value for p in source.metadata_props}
    if canonical_precision(props.get("tadp.precision", "f32")) != "f32":
        raise ExportError(f"{fp32_path} is already {props['tadp.precision']}; quantize the float32 export")
    kept = float_kept_nodes(source, keep_first, keep_last)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        staged = Path(scratch) / "int8.onnx"
        quantize_static(
            str(fp32_path), str(staged), _Frames(clouds), quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(operators), per_channel=True, activation_type=QuantType.QInt8,
            weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=kept,
            extra_options={"WeightSymmetric": True, "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1}, **averaging},
        )
        model = onnx.load(str(staged))
    domains = {node.domain for node in model.graph.node}
    if not domains <= STANDARD_DOMAINS:
        raise ExportError(f"quantization left non-standard operator domains: {sorted(domains - STANDARD_DOMAINS)}")
    quantized = _quantized_consumers(model)
    if not quantized:
        raise ExportError("quantization changed no operator (no Conv, ConvTranspose or MatMul with a float input)")
    record = {**(calibration or {"frames": len(clouds)}), "method": method, "activations": "int8 per-tensor",
              "weights": "int8 per-channel symmetric", "scope": scope, "operators": list(operators),
              "float32_nodes": kept}
    props.update({"tadp.precision": "int8", "tadp.calibration": json.dumps(record),
                  "tadp.float32_sha256": file_sha256(fp32_path)})
    model.producer_name = source.producer_name
    model.producer_version = source.producer_version
    save_checked(model, out_path, props)
    return QuantizeReport(out_path, out_path.stat().st_size, quantized, props, kept)


def _quantized_consumers(model: onnx.ModelProto) -> dict[str, int]:
    """Operators of :data:`QUANTIZED_OPS` whose weights are int8 (read through a ``DequantizeLinear``), by type.
    (A float32-kept node may still read a dequantized activation that a quantized neighbour shares.)"""
    dequantized = {node.output[0] for node in model.graph.node if node.op_type == "DequantizeLinear"}
    counts: dict[str, int] = {}
    for node in model.graph.node:
        if node.op_type in QUANTIZED_OPS and len(node.input) > 1 and node.input[1] in dequantized:
            counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts

