"""``tadp accuracy``: every runtime x precision against float32 onnxruntime, measured on detections.

For each combination of file (float32, int8), runtime (onnxruntime, OpenVINO) and inference precision (f32,
bf16), on the held-out synthetic validation split and on the real KITTI frames:

* ``matched``: the share of the reference's boxes (float32 file in onnxruntime, after NMS) that the combination
  also finds: a box of the same label at BEV IoU >= 0.5, each box matched once, best score first;
* ``AP40 3d``: Car 3-D AP40 at IoU 0.7, Moderate, on the synthetic split, and its delta from the reference;
* ``recall``: labelled cars found at BEV IoU >= 0.5 on the real frames, and false positives;
* ``ms``: the median time per frame (``raw`` + NMS) over the split.

Nothing is tuned here: the score threshold is the file's. The real frames are only measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.evaluation import evaluate_frames
from tadp.core.geometry import bev_iou
from tadp.core.kitti import read_points

__all__ = ["Combination", "combinations", "matched_share", "compare_runtimes", "to_markdown"]


@dataclass(frozen=True)
class Combination:
    file: str  # "f32" or "int8"
    runtime: str
    precision: str

    @property
    def name(self) -> str:
        return f"{self.file} file, {self.runtime} {self.precision}"


def combinations(files: dict[str, Path], openvino: bool, bf16: bool = True) -> list[Combination]:
    """Every runnable combination, the reference (float32 file, onnxruntime f32) first; OpenVINO's bf16 only
    with ``bf16`` (a CPU with bf16 units)."""
    out = []
    for file in files:
        out.append(Combination(file, "onnxruntime", "f32"))
        if openvino:
            out += [Combination(file, "openvino", "f32")] + ([Combination(file, "openvino", "bf16")] if bf16 else [])
    return out


def matched_share(reference: list[tuple], other: list[tuple], min_iou: float = 0.5) -> tuple[int, int]:
    """(matched, total) over frames: reference boxes with a same-label box of ``other`` at BEV IoU >= min_iou,
    one to one, the reference's best-scored boxes matched first. Each frame is ``(boxes [M, 7], scores [M],
    labels [M])``."""
    matched = total = 0
    for (rb, rs, rl), (ob, _, ol) in zip(reference, other):
        total += len(rb)
        if not len(rb) or not len(ob):
            continue
        iou = np.where(rl[:, None] == ol[None, :], bev_iou(rb, ob), 0.0)
        taken: set[int] = set()
        for i in np.argsort(-rs):
            candidates = [j for j in np.argsort(-iou[i]) if iou[i, j] >= min_iou and j not in taken]
            if candidates:
                taken.add(int(candidates[0]))
                matched += 1
    return matched, total


def _detect_all(detector, clouds: dict[str, np.ndarray]) -> tuple[dict, list[float]]:
    predictions, seconds = {}, []
    for frame, points in clouds.items():
        started = time.perf_counter()
        result = detector.detect(points)
        seconds.append(time.perf_counter() - started)
        predictions[frame] = (result.array, result.scores, result.labels)
    return predictions, seconds


def compare_runtimes(files: dict[str, str | Path], val_dir: str | Path, kitti_dir: str | Path | None = None,
                     val_frames: int | None = None, threads: int = 2, openvino: bool | None = None) -> dict:
    """The table of the module docstring. ``files``: ``{"f32": path, "int8": path}`` (int8 optional)."""
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import cpu_capabilities, openvino_available, openvino_bf16_supported

    openvino = openvino_available() if openvino is None else openvino
    bf16 = openvino and openvino_bf16_supported()
    not_run = {} if bf16 or not openvino else {
        "openvino bf16": f"this CPU has no bf16 units (OpenVINO's capabilities: {', '.join(cpu_capabilities())})"}
    files = {k: Path(v) for k, v in files.items()}
    val_dir = Path(val_dir)
    names = sorted(p.stem for p in (val_dir / "velodyne").glob("*.bin"))[:val_frames]
    val = {n: read_points(val_dir / "velodyne" / f"{n}.bin") for n in names}
    real = {}
    if kitti_dir is not None:
        kitti_dir = Path(kitti_dir)
        real = {p.stem: read_points(p) for p in sorted((kitti_dir / "velodyne").glob("*.bin"))}
    rows, reference = [], None
    for combo in combinations(files, openvino, bf16):
        detector = Detector(files[combo.file], threads=threads, runtime=combo.runtime, precision=combo.precision)
        class_names = detector.post.class_names
        detector.detect(next(iter(val.values())))  # warm-up: first-run allocations and compilation
        val_pred, seconds = _detect_all(detector, val)
        row = {"file": combo.file, "runtime": combo.runtime, "precision": combo.precision, "name": combo.name,
               "ms_median": 1e3 * float(np.median(seconds)), "val": evaluate_frames(val_dir, val_pred, names,
                                                                                     class_names)}
        if real:
            real_pred, _ = _detect_all(detector, real)
            row["real"] = evaluate_frames(kitti_dir, real_pred, list(real), class_names)["recall"]
        else:
            real_pred = {}
        if reference is None:
            reference = (val_pred, real_pred, row)
        ref_val, ref_real, ref_row = reference
        row["val_matched"] = matched_share([ref_val[n] for n in names], [val_pred[n] for n in names])
        if real:
            row["real_matched"] = matched_share([ref_real[n] for n in real], [real_pred[n] for n in real])
        row["ap40_3d_delta"] = row["val"]["3d_AP40_moderate"] - ref_row["val"]["3d_AP40_moderate"]
        rows.append(row)
    return {"val_dir": str(val_dir), "val_frames": len(names), "kitti_dir": str(kitti_dir) if real else None,
            "threads": threads, "openvino": openvino, "rows": rows, "not_run": not_run}


def to_markdown(report: dict) -> str:
    lines = [f"Synthetic validation split: {report['val_frames']} frames of `{report['val_dir']}`; real frames: "
             f"`{report['kitti_dir']}`; {report['threads']} threads. Reference: the float32 file in onnxruntime.", "",
             "| file | runtime | precision | ms/frame (median) | boxes matched, val | Car 3D AP40 @0.7 mod. | "
             "delta | real cars found | real FP | boxes matched, real |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["rows"]:
        vm, vt = r["val_matched"]
        real = r.get("real")
        rm = r.get("real_matched")
        lines.append(
            f"| {r['file']} | {r['runtime']} | {r['precision']} | {r['ms_median']:.0f} | "
            f"{vm}/{vt} ({100 * vm / max(vt, 1):.1f}%) | {r['val']['3d_AP40_moderate']:.2f} | "
            f"{r['ap40_3d_delta']:+.2f} | "
            + (f"{real['found']}/{real['total']} | {real['false_positives']} | {rm[0]}/{rm[1]} |" if real else
               "- | - | - |"))
    for combo, why in report.get("not_run", {}).items():
        lines += ["", f"Not run, `{combo}`: {why}."]
    return "\n".join(lines)
