"""The same preset as file x runtime x precision: end-to-end graph time per cloud, side by side in one run.

Files: the float32 export and its int8 QDQ quantization (calibrated on generated scans). Runtimes: onnxruntime
(f32) and, when installed, OpenVINO at f32 and bf16. Run in a spawned process that does no torch compute (see
:mod:`tadp.bench.ort_profile`). Per-stage times come from onnxruntime's profiler for the float32 file
(:mod:`tadp.bench.ort_profile`); OpenVINO and the int8 file are timed end to end.
"""

from __future__ import annotations

import numpy as np

from tadp.core.timing import median_ms

__all__ = ["RUNTIME_COMBINATIONS", "runtime_worker"]

RUNTIME_COMBINATIONS = (("f32", "onnxruntime", "f32"), ("f32", "openvino", "f32"), ("f32", "openvino", "bf16"),
                        ("int8", "onnxruntime", "f32"), ("int8", "openvino", "f32"), ("int8", "openvino", "bf16"))


def runtime_worker(files: dict[str, str], clouds: dict[str, np.ndarray], threads: int,
                   repeat: int) -> tuple[dict, dict]:
    """``({"<file> <runtime> <precision>": {cloud: ms}}, {"<file> <runtime> <precision>": why})``: the times of
    every combination that runs here, and why each one installed here could not be compiled on this CPU."""
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import OpenVinoCompileError, openvino_available

    out: dict[str, dict[str, float]] = {}
    unavailable: dict[str, str] = {}
    for file, runtime, precision in RUNTIME_COMBINATIONS:
        if file not in files or (runtime == "openvino" and not openvino_available()):
            continue
        key = f"{file} {runtime} {precision}"
        try:
            detector = Detector(files[file], threads=threads, runtime=runtime, precision=precision)
        except OpenVinoCompileError as error:
            unavailable[key] = str(error)
            continue
        out[key] = {name: median_ms(lambda: detector.raw(points), repeat) for name, points in clouds.items()}
    return out, unavailable
