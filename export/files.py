"""A model to its shipped file, as ``tadp export`` writes it: float32, or int8 (QDQ) from a float32 export.

``tadp export``, ``tadp serve`` (which exports the default preset when its file is missing) and scripts call
:func:`export_file`; :func:`trace_points` is the cloud the exporter traces with."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

__all__ = ["trace_points", "with_columns", "export_file"]


def with_columns(points: np.ndarray, columns: int) -> np.ndarray:
    """An (x, y, z, reflectance) scan with ``columns`` columns: extra columns are zero (a single sweep's time
    offset)."""
    if columns == points.shape[1]:
        return points
    return np.concatenate([points, np.zeros((len(points), columns - points.shape[1]), np.float32)], axis=1)


def trace_points(columns: int = 4) -> np.ndarray:
    """A generated camera-view scan (``[N, columns]`` float32). The trace input only has to exercise the graph;
    its size is a dynamic axis, and a generated frame keeps an export independent of any data set."""
    from tadp.core.kitti import fov_mask
    from tadp.models.training.synth import KITTI_CALIBRATION, generate_frame

    points, _ = generate_frame(0)
    return with_columns(points[fov_mask(points, KITTI_CALIBRATION)], columns)


def export_file(model, out: str | Path, *, checkpoint: str | Path | None = None, source: dict | None = None,
                precision: str = "f32", calibration_frames: int = 32, calibration_method: str | None = None,
                int8_scope: str = "all", calibration_real: str | Path | None = None) -> list:
    """Write ``model`` to ``out`` and return the reports (:class:`~tadp.export.onnx_export.ExportReport`, then for
    int8 the :class:`~tadp.export.quantize.QuantizeReport`). ``checkpoint``: the weights it holds (recorded in
    the metadata; None: a fixed-seed initialisation, marked NOT TRAINED); ``source``: extra metadata (an
    OpenPCDet config's name and hash); ``precision``: ``f32``, or ``int8`` calibrated on
    ``calibration_frames`` generated scans plus, with ``calibration_real``, the real frames of that KITTI-layout
    folder (the adaptation frames; never the test frames)."""
    from .onnx_export import export_onnx

    from tadp.core.precision import canonical_precision

    precision = canonical_precision(precision)
    if precision not in ("f32", "int8"):
        raise ValueError(f"precision must be f32 or int8, got {precision!r}")
    points = trace_points(model.config.point_features)
    if precision == "f32":
        return [export_onnx(model, out, points, checkpoint=checkpoint, source=source or {})]
    from .quantize import DEFAULT_METHOD, calibration_clouds, calibration_record, quantize_int8, real_calibration_clouds

    with tempfile.TemporaryDirectory() as scratch:
        fp32 = Path(scratch) / "fp32.onnx"
        exported = export_onnx(model, fp32, points, checkpoint=checkpoint, source=source or {})
        clouds = calibration_clouds(calibration_frames)
        real, real_ids = real_calibration_clouds(calibration_real) if calibration_real else ([], [])
        clouds = [with_columns(c, model.config.point_features) for c in clouds + real]
        quantized = quantize_int8(fp32, out, clouds, method=calibration_method or DEFAULT_METHOD,
                                  calibration=calibration_record(calibration_frames, real=calibration_real,
                                                                 real_frames=real_ids), scope=int8_scope)
    return [exported, quantized]
