"""The same preset as file x runtime x precision: end-to-end graph time per cloud, side by side in one run.

Files: the float32 export and its int8 QDQ quantization (calibrated on generated scans). Runtimes: onnxruntime
(f32) and, when installed, OpenVINO at f32 and bf16. Run in a spawned process that does no torch compute (see
:mod:`tadp.bench.ort_profile`). Per-stage times come from onnxruntime's profiler for the float32 file
(:mod:`tadp.bench.ort_profile`); OpenVINO and the int8 file are timed end to end. Each combination's boxes
before NMS are held against the float32 file's in onnxruntime (:func:`pre_nms_agreement`), so a speed-up is read
beside what it changes.
"""

from __future__ import annotations

import numpy as np

from tadp.core.timing import median_ms

__all__ = ["RUNTIME_COMBINATIONS", "PRE_NMS_TOP", "pre_nms_agreement", "runtime_worker"]

RUNTIME_COMBINATIONS = (("f32", "onnxruntime", "f32"), ("f32", "openvino", "f32"), ("f32", "openvino", "bf16"),
                        ("int8", "onnxruntime", "f32"), ("int8", "openvino", "f32"), ("int8", "openvino", "bf16"))


# The reference's best-scored boxes per frame that :func:`pre_nms_agreement` looks for, among twice as many of the
# other's: a box ranked 100th in one and 101st in the other is the same box, not a lost one.
PRE_NMS_TOP = 100


def _best(raw: tuple, top: int) -> tuple:
    boxes, scores, labels = (np.asarray(a) for a in raw)
    order = np.argsort(-scores, kind="stable")[:top]
    return boxes[order], scores[order], labels[order]


def pre_nms_agreement(reference: list[tuple], other: list[tuple], top: int = PRE_NMS_TOP) -> dict:
    """How far ``other``'s boxes before NMS are from ``reference``'s, over frames (each ``(boxes [M, 7], scores
    [M], labels [M])``, as ``Detector.raw`` returns them): the reference's ``top`` best-scored boxes per frame,
    each matched one to one with one of ``other``'s ``2 * top`` best at BEV IoU >= 0.5 and the same label
    (:func:`tadp.bench.accuracy.matched_pairs`). ``{"matched", "total", "worst_score_difference",
    "mean_score_difference"}``; the score differences are absolute, over the matched pairs (None without any)."""
    from tadp.bench.accuracy import matched_pairs

    matched = total = 0
    differences: list[float] = []
    for ref, oth in zip(reference, other):
        ref, oth = _best(ref, top), _best(oth, 2 * top)
        pairs = matched_pairs(ref, oth)
        matched += len(pairs)
        total += len(ref[0])
        differences += [abs(float(ref[1][i]) - float(oth[1][j])) for i, j in pairs]
    return {"matched": matched, "total": total,
            "worst_score_difference": max(differences) if differences else None,
            "mean_score_difference": float(np.mean(differences)) if differences else None}


def runtime_worker(files: dict[str, str], clouds: dict[str, np.ndarray], threads: int,
                   repeat: int) -> tuple[dict, dict, dict]:
    """``({"<file> <runtime> <precision>": {cloud: ms}}, {"<file> <runtime> <precision>": why}, {"<file>
    <runtime> <precision>": pre_nms_agreement})``: the times of every combination that runs here, why each one
    installed here could not be compiled on this CPU, and how far each one's boxes before NMS are from the first
    combination's (the float32 file in onnxruntime) over ``clouds``."""
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import OpenVinoCompileError, openvino_available

    out: dict[str, dict[str, float]] = {}
    unavailable: dict[str, str] = {}
    agreement: dict[str, dict] = {}
    reference = None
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
        raw = [detector.raw(points) for points in clouds.values()]
        if key == "f32 onnxruntime f32":  # the reference: RUNTIME_COMBINATIONS' first
            reference = raw
        elif reference is not None:
            agreement[key] = pre_nms_agreement(reference, raw)
    return out, unavailable, agreement
