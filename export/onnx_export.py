"""torch -> one standard-operator ONNX file (dynamo exporter, opset 18), simplified, checked, self-describing."""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

import tadp
from tadp.core.stages import STAGE_OUTPUTS
from tadp.models import SingleStageDetector
from tadp.models.build import describe_weights
from tadp.runtime.contract import OUTPUTS

from .adapters import PredictAdapter, StagesAdapter
from .graph_passes import (drop_index_casts, fold_constant_reshapes, fold_scales_into_matmul_weights,
                           squeeze_nonzero_directly, uniform_initializers_to_ops)

__all__ = ["ExportReport", "ExportError", "export_onnx", "file_sha256", "save_checked", "STANDARD_DOMAINS",
           "OPSET"]

OPSET = 18
STANDARD_DOMAINS = {"", "ai.onnx"}


class ExportError(RuntimeError):
    """The exported graph is not what we ship: a non-standard operator, a failed check."""


@dataclass
class ExportReport:
    path: Path
    seconds: float
    size_bytes: int
    operators: dict[str, int]
    simplifier: str
    metadata: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        ops = ", ".join(f"{k} {v}" for k, v in sorted(self.operators.items(), key=lambda kv: (-kv[1], kv[0])))
        return (f"wrote {self.path} ({self.size_bytes / 1e6:.2f} MB) in {self.seconds:.1f} s; simplified by "
                f"{self.simplifier}; {sum(self.operators.values())} nodes, {len(self.operators)} operator "
                f"types, all in the standard ONNX domain (opset {OPSET}):\n  {ops}")


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _translation_table() -> dict:
    """Integer ``//`` in the graph only ever sees non-negative operands (the index maps keep them so), where
    ONNX's truncating integer Div is exact; the exporter's generic lowering adds a slow Mod and a sign fix."""
    from onnxscript import opset18 as op

    def floor_divide_non_negative(a, b):
        return op.Div(a, b)

    return {torch.ops.aten.floor_divide.default: floor_divide_non_negative}


class _ExporterNoise(logging.Filter):
    """Drops two notices that say nothing about our graph and would bury the export summary and any real warning:
    onnx_ir's, once per empty-list attribute (``axes=[]`` and the like), that its type is ambiguous and taken as
    INTS (which every such attribute of ours is); and the exporter's that torchvision's ops are not registered
    (the project does not use torchvision)."""

    NOTICES = ("Attribute type is ambiguous", "torchvision is not installed")
    LOGGERS = ("onnx_ir._convenience", "torch.onnx._internal.exporter._registration")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(notice in message for notice in self.NOTICES)


def _simplify(model: onnx.ModelProto) -> tuple[onnx.ModelProto, str]:
    try:
        import onnxsim

        # Large zero-filled lookup grids stay as ops (ConstantOfShape) instead of bloating the file.
        simplified, ok = onnxsim.simplify(model, tensor_size_threshold="64KB")
        if ok:
            return simplified, f"onnxsim {onnxsim.__version__}"
        reason = "its check failed"
    except Exception as error:  # onnxsim fails on some dynamic graphs; onnxslim is the fallback
        reason = f"{type(error).__name__}: {error}"
    import onnxslim

    print(f"onnxsim could not simplify the graph ({reason}); using onnxslim")
    return onnxslim.slim(model), f"onnxslim {onnxslim.__version__} (onnxsim failed: {reason})"


def _metadata(model: SingleStageDetector, checkpoint: str | Path | None, seed: int,
              source: dict[str, str] | None = None) -> dict[str, str]:
    import onnxruntime
    import onnxsim

    config = model.config
    post = config.post
    weights = describe_weights(checkpoint, seed)
    sha = file_sha256(checkpoint) if checkpoint is not None else ""
    return {
        "tadp.preset": config.name,
        "tadp.config": config.to_json(),
        "tadp.class_names": json.dumps(list(config.class_names)),
        "tadp.point_range": json.dumps(list(config.voxel.point_range)),
        "tadp.voxel_size": json.dumps(list(config.voxel.voxel_size)),
        "tadp.anchors": json.dumps([a.__dict__ for a in config.anchors]),
        "tadp.nms": json.dumps({"iou": post.nms_iou, "max_detections": post.max_detections,
                                "score_threshold": post.score_threshold, "pre_nms_top_k": post.pre_nms_top_k,
                                "groups": config.nms_groups}),
        "tadp.weights": weights,
        "tadp.checkpoint_sha256": sha,
        "tadp.seed": str(seed),
        "tadp.versions": json.dumps({"tadp": tadp.__version__, "torch": torch.__version__,
                                     "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
                                     "onnxsim": onnxsim.__version__, "opset": OPSET}),
        "tadp.point_columns": json.dumps(list(config.point_columns)),
        **({"tadp.source": json.dumps(source)} if source else {}),
        "tadp.contract": json.dumps({"inputs": {"points": ["num_points", config.point_features]},
                                     "outputs": {o.name: list(o.dims) for o in OUTPUTS}}),
        **_checkpoint_operating_threshold(checkpoint),
    }


def _checkpoint_operating_threshold(checkpoint: str | Path | None) -> dict[str, str]:
    """The operating threshold and score map a ``.safetensors`` checkpoint records (``tadp.operating_threshold``,
    ``tadp.score_calibration``: :mod:`tadp.export.threshold`, :mod:`tadp.export.calibration`), to carry into the
    file."""
    if checkpoint is None or Path(checkpoint).suffix != ".safetensors":
        return {}
    from safetensors import safe_open

    with safe_open(str(checkpoint), "pt") as f:
        metadata = f.metadata() or {}
    from tadp.core.pipeline import OPERATING_THRESHOLD_KEY, SCORE_CALIBRATION_KEY

    return {key: metadata[key] for key in (OPERATING_THRESHOLD_KEY, SCORE_CALIBRATION_KEY) if key in metadata}


def save_checked(model: onnx.ModelProto, path: str | Path, metadata: dict[str, str], check: bool = True) -> None:
    """Replace the file's ``metadata_props`` by ``metadata``, save, and run ``onnx.checker`` (full check)."""
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    if check:
        try:
            onnx.checker.check_model(str(path), full_check=True)
        except onnx.checker.ValidationError as error:
            raise ExportError(f"onnx.checker rejected {path}: {error}") from error


def export_onnx(model: SingleStageDetector, path: str | Path, example_points: np.ndarray | torch.Tensor, *,
                checkpoint: str | Path | None = None, seed: int = 0, stages: bool = False,
                simplify: bool = True, source: dict[str, str] | None = None,
                unsimplified_copy: str | Path | None = None) -> ExportReport:
    """Export ``model`` to ``path``.

    ``example_points [N, C]`` (C: the model's point columns) only drive the trace: the number of points is a
    dynamic axis (0 included), and every size downstream of it (voxels, sites, detections) is data-dependent in
    the graph. With ``stages``, the graph also outputs every intermediate stage (for :mod:`tadp.export.parity`).
    ``source``: where the model's config came from (an OpenPCDet YAML's name and sha256), as ``tadp.source``.
    ``unsimplified_copy``: also write the same trace unsimplified there (the node names the stage profiler
    attributes), as ``simplify=False`` would, without tracing twice."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model = model.eval()
    adapter = (StagesAdapter(model) if stages else PredictAdapter(model)).eval()
    output_names = [o.name for o in OUTPUTS] + (list(STAGE_OUTPUTS) if stages else [])
    points = torch.as_tensor(np.asarray(example_points, dtype=np.float32))
    noise, loggers = _ExporterNoise(), [logging.getLogger(name) for name in _ExporterNoise.LOGGERS]
    for logger in loggers:
        logger.addFilter(noise)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # torch's own pytree deprecation, raised inside the exporter, not by anything we call.
            warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
            program = torch.onnx.export(
                adapter, (points,), dynamo=True, opset_version=OPSET, input_names=["points"],
                output_names=output_names, dynamic_shapes=({0: torch.export.Dim("num_points", min=0)},),
                custom_translation_table=_translation_table(), verbose=False)
    finally:
        for logger in loggers:
            logger.removeFilter(noise)
    traced = program.model_proto
    metadata = _metadata(model, checkpoint, seed, source)
    if unsimplified_copy is not None:
        copy = onnx.ModelProto()
        copy.CopyFrom(traced)
        _finish(copy, Path(unsimplified_copy), metadata)
    simplifier = "none"
    onnx_model = traced
    if simplify:
        onnx_model, simplifier = _simplify(traced)
    _finish(onnx_model, path, metadata)
    operators = dict(collections.Counter(node.op_type for node in onnx_model.graph.node))
    return ExportReport(path, time.perf_counter() - start, path.stat().st_size, operators, simplifier, metadata)


def _finish(onnx_model: onnx.ModelProto, path: Path, metadata: dict[str, str]) -> None:
    """What every exported graph gets after the trace (and the simplifier): large constant tables as ops, no
    Casts between index types, no Transpose between NonZero and its Squeeze, constant kernels reshaped ahead of
    time, the sparse GEMMs' BatchNorm scales in their weights, the contract's axis names, the standard-domain
    check, metadata; then saved and checked."""
    uniform_initializers_to_ops(onnx_model)
    drop_index_casts(onnx_model)
    squeeze_nonzero_directly(onnx_model)
    fold_constant_reshapes(onnx_model)
    fold_scales_into_matmul_weights(onnx_model)
    # Name the dynamic output axes as the contract does (the exporter's are generated).
    for output in onnx_model.graph.output[:len(OUTPUTS)]:
        output.type.tensor_type.shape.dim[0].dim_param = "num_detections"
    onnx_model.graph.input[0].type.tensor_type.shape.dim[0].dim_param = "num_points"
    domains = {node.domain for node in onnx_model.graph.node}
    if not domains <= STANDARD_DOMAINS:
        raise ExportError(f"non-standard operator domains in the graph: {sorted(domains - STANDARD_DOMAINS)}")
    onnx_model.producer_name = "tadp"
    onnx_model.producer_version = tadp.__version__
    save_checked(onnx_model, path, metadata)
