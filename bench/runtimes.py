"""The same preset as file x runtime x precision: end-to-end graph time per cloud, side by side in one run.

Files: the float32 export and its int8 QDQ quantization (calibrated on generated scans). Runtimes: onnxruntime
(f32) and, when installed, OpenVINO at f32 and bf16. Run in a spawned process that does no torch compute (see
:mod:`tadp.bench.profile`). Per-stage times come from onnxruntime's profiler for the float32 file
(:mod:`tadp.bench.profile`); OpenVINO and the int8 file are timed end to end.
"""

from __future__ import annotations

import numpy as np

from .timing import median_ms

__all__ = ["RUNTIME_COMBINATIONS", "runtime_worker"]

RUNTIME_COMBINATIONS = (("fp32", "onnxruntime", "f32"), ("fp32", "openvino", "f32"), ("fp32", "openvino", "bf16"),
                        ("int8", "onnxruntime", "f32"), ("int8", "openvino", "f32"), ("int8", "openvino", "bf16"))


def runtime_worker(files: dict[str, str], clouds: dict[str, np.ndarray], threads: int, repeat: int) -> dict:
    """``{"<file> <runtime> <precision>": {cloud: ms}}`` for every combination that can run here."""
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import openvino_available

    out: dict[str, dict[str, float]] = {}
    for file, runtime, precision in RUNTIME_COMBINATIONS:
        if file not in files or (runtime == "openvino" and not openvino_available()):
            continue
        detector = Detector(files[file], threads=threads, runtime=runtime, precision=precision)
        out[f"{file} {runtime} {precision}"] = {name: median_ms(lambda: detector.raw(points), repeat)
                                                for name, points in clouds.items()}
    return out
