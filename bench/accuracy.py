"""``tadp accuracy``: every runtime x precision against float32 onnxruntime, measured on detections.

For each combination of file (float32, int8), runtime (onnxruntime, OpenVINO) and inference precision (f32,
bf16), on the held-out synthetic validation split and on the real KITTI frames:

* ``matched``: the share of the reference's boxes (float32 file in onnxruntime, after NMS) that the combination
  also finds: a box of the same label at BEV IoU >= 0.5, each box matched once, best score first;
* ``AP40 3d``: Car 3-D AP40 at IoU 0.7, Moderate, on the synthetic split, and its delta from the reference;
  given further held-out splits (disjoint seeds), the AP40 on each, their mean and the AP40 of all their frames
  pooled: one split's AP40 moves by a whole recall point (2.5 % of its precision) when a few boxes cross IoU 0.7,
  and where that point falls differs from split to split;
* ``recall``: labelled cars found at BEV IoU >= 0.5 on the real frames, and false positives;
* ``ms``: the median time per frame (``raw`` + NMS) over the split;
* ``box noise``: how far the combination moves the reference's matched boxes on the synthetic split (root mean
  square per box parameter and score, and the mean 3-D IoU of the pairs), and the AP40 of the reference's own
  boxes jittered by Gaussian noise of that size (five seeds): the split's AP40 falls by as much for the reference
  moved alike, so a delta above reads against it as the metric's sensitivity to a box moved a few centimetres
  (AP40's last recall point is reached or missed by a few boxes near IoU 0.7), not as detections lost; and the
  same with that noise scaled down (:data:`JITTER_SCALES`): how small a noise the split's AP40 already falls by.

Nothing is tuned here: the score threshold is the file's. The real frames are only measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.evaluation import evaluate_frames, evaluate_pooled
from tadp.core.geometry import bev_iou
from tadp.core.kitti import read_points

__all__ = ["AP40_TOLERANCE", "JITTER_SCALES", "Combination", "SplitError", "combinations", "matched_pairs",
           "matched_share", "box_noise", "jittered_ap40", "compare_runtimes", "to_markdown"]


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


def matched_pairs(reference: tuple, other: tuple, min_iou: float = 0.5) -> list[tuple[int, int]]:
    """One frame's ``(reference index, other index)`` pairs: each reference box with the same-label box of ``other``
    of the highest BEV IoU >= min_iou not taken yet, one to one, the reference's best-scored boxes first. Each
    frame is ``(boxes [M, 7], scores [M], labels [M])``."""
    (rb, rs, rl), (ob, _, ol) = reference, other
    if not len(rb) or not len(ob):
        return []
    iou = np.where(rl[:, None] == ol[None, :], bev_iou(rb, ob), 0.0)
    taken: set[int] = set()
    pairs = []
    for i in np.argsort(-rs):
        candidates = [j for j in np.argsort(-iou[i]) if iou[i, j] >= min_iou and j not in taken]
        if candidates:
            taken.add(int(candidates[0]))
            pairs.append((int(i), int(candidates[0])))
    return pairs


def matched_share(reference: list[tuple], other: list[tuple], min_iou: float = 0.5) -> tuple[int, int]:
    """(matched, total) over frames: the reference boxes :func:`matched_pairs` pairs with a box of ``other``."""
    matched = sum(len(matched_pairs(r, o, min_iou)) for r, o in zip(reference, other))
    return matched, sum(len(r[0]) for r in reference)


# The box parameters :func:`box_noise` measures, in the boxes' column order, and the score after them.
BOX_PARAMETERS = ("x", "y", "z", "l", "w", "h", "yaw")
# Fractions of a combination's box noise that the reference's boxes are also moved by, besides the whole of it.
JITTER_SCALES = (0.1, 0.25, 0.5)
# An AP40 delta the int8 target allows; the scaled-noise table counts the seeds that fall by more.
AP40_TOLERANCE = 1.0


def box_noise(reference: list[tuple], other: list[tuple]) -> dict:
    """How far ``other`` moves the reference's boxes over frames (:func:`matched_pairs`): ``{"pairs": n, "rms":
    {x, y, z, l, w, h (m), yaw (rad, the difference wrapped to [-pi/2, pi/2): a box turned half a turn is the same
    box), score}, "mean_iou_3d": of the pairs}``."""
    from tadp.core.geometry import iou_3d

    diffs, ious = [], []
    for r, o in zip(reference, other):
        for i, j in matched_pairs(r, o):
            d = np.asarray(o[0][j, :7], np.float64) - np.asarray(r[0][i, :7], np.float64)
            d[6] = (d[6] + np.pi / 2) % np.pi - np.pi / 2
            diffs.append(np.append(d, float(o[1][j]) - float(r[1][i])))
            ious.append(float(iou_3d(r[0][i:i + 1, :7], o[0][j:j + 1, :7])[0, 0]))
    if not diffs:
        return {"pairs": 0, "rms": None, "mean_iou_3d": None}
    rms = np.sqrt(np.mean(np.square(diffs), axis=0))
    return {"pairs": len(diffs), "rms": dict(zip(BOX_PARAMETERS + ("score",), map(float, rms))),
            "mean_iou_3d": float(np.mean(ious))}


def jittered_ap40(root: Path, predictions: dict, frames: list[str], class_names, rms: dict,
                  seeds: int = 5) -> list[float]:
    """Car 3-D AP40 (Moderate, IoU 0.7) of ``predictions`` with each box parameter moved by Gaussian noise of
    standard deviation ``rms[parameter]`` (scores and labels kept), once per seed 0..seeds-1."""
    sigma = np.array([rms[p] for p in BOX_PARAMETERS])
    out = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        moved = {}
        for frame in frames:
            boxes, scores, labels = predictions[frame]
            boxes = np.array(boxes, np.float64, copy=True)
            if len(boxes):
                boxes[:, :7] += rng.normal(size=(len(boxes), 7)) * sigma
                boxes[:, 3:6] = np.maximum(boxes[:, 3:6], 1e-3)
            moved[frame] = (boxes.astype(np.float32), scores, labels)
        out.append(evaluate_frames(root, moved, frames, class_names)["3d_AP40_moderate"])
    return out


def _detect_all(detector, clouds: dict[str, np.ndarray]) -> tuple[dict, list[float]]:
    predictions, seconds = {}, []
    for frame, points in clouds.items():
        started = time.perf_counter()
        result = detector.detect(points)
        seconds.append(time.perf_counter() - started)
        predictions[frame] = (result.array, result.scores, result.labels)
    return predictions, seconds


def _frame_names(split: Path, limit: int | None) -> list[str]:
    return sorted(p.stem for p in (split / "velodyne").glob("*.bin"))[:limit]


def _split_ap40(detector, splits: list[Path], limit: int | None, first: dict,
                first_ap40: float) -> tuple[list[dict], dict]:
    """Per split ``{"dir", "frames", "3d_AP40_moderate"}`` and the pooled ``{"frames", "3d_AP40_moderate"}``;
    ``first``, ``first_ap40``: the predictions on ``splits[0]`` and their AP40, already made. The other splits are
    read a frame at a time: a thousand full sweeps do not fit in memory at once."""
    class_names = detector.post.class_names
    parts = [(splits[0], first, _frame_names(splits[0], limit))]
    for split in splits[1:]:
        names, predictions = _frame_names(split, limit), {}
        for name in names:
            result = detector.detect(read_points(split / "velodyne" / f"{name}.bin"))
            predictions[name] = (result.array, result.scores, result.labels)
        parts.append((split, predictions, names))
    per_split = [{"dir": str(split), "frames": len(names),
                  "3d_AP40_moderate": first_ap40 if k == 0 else
                  evaluate_frames(split, predictions, names, class_names)["3d_AP40_moderate"]}
                 for k, (split, predictions, names) in enumerate(parts)]
    pooled = {"frames": sum(len(names) for _, _, names in parts),
              "3d_AP40_moderate": evaluate_pooled(parts, class_names)["3d_AP40_moderate"]}
    return per_split, pooled


class SplitError(ValueError):
    """A held-out split :func:`compare_runtimes` cannot measure on."""


def _check_splits(splits: list[Path]) -> None:
    """Refuse, before any detection, a split without frames or labels, and one given twice (pooled, its frames
    would count twice)."""
    if not splits:
        raise SplitError("no held-out split given")
    seen = set()
    for split in splits:
        if not any((split / "velodyne").glob("*.bin")):
            raise SplitError(f"{split} has no frames (velodyne/*.bin)")
        if not (split / "label_2").is_dir():
            raise SplitError(f"{split} has no labels (label_2/)")
        if split.resolve() in seen:
            raise SplitError(f"{split} is given twice")
        seen.add(split.resolve())


def compare_runtimes(files: dict[str, str | Path], val_dirs: str | Path | list, kitti_dir: str | Path | None = None,
                     val_frames: int | None = None, threads: int = 2, openvino: bool | None = None) -> dict:
    """The table of the module docstring. ``files``: ``{"f32": path, "int8": path}`` (int8 optional).
    ``val_dirs``: the held-out synthetic split, or a list of them (disjoint seeds): every figure is measured on the
    first; with more than one, each row also has ``held_out`` (AP40 per split) and ``pooled`` (over all their
    frames). ``val_frames``: the first N frames of each."""
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import cpu_capabilities, openvino_available, openvino_bf16_supported

    openvino = openvino_available() if openvino is None else openvino
    bf16 = openvino and openvino_bf16_supported()
    not_run = {} if bf16 or not openvino else {
        "openvino bf16": f"this CPU has no bf16 units (OpenVINO's capabilities: {', '.join(cpu_capabilities())})"}
    files = {k: Path(v) for k, v in files.items()}
    splits = [Path(v) for v in ([val_dirs] if isinstance(val_dirs, (str, Path)) else val_dirs)]
    _check_splits(splits)
    val_dir = splits[0]
    names = _frame_names(val_dir, val_frames)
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
        if len(splits) > 1:
            row["held_out"], row["pooled"] = _split_ap40(detector, splits, val_frames, val_pred,
                                                         row["val"]["3d_AP40_moderate"])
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
        if row is not ref_row:
            row["box_noise"] = box_noise([ref_val[n] for n in names], [val_pred[n] for n in names])
            if row["box_noise"]["rms"] is not None:
                rms = row["box_noise"]["rms"]
                row["jittered_reference_ap40"] = jittered_ap40(val_dir, ref_val, names, class_names, rms)
                row["jittered_reference_ap40_scaled"] = {
                    str(scale): jittered_ap40(val_dir, ref_val, names, class_names,
                                              {k: v * scale for k, v in rms.items()}) for scale in JITTER_SCALES}
        rows.append(row)
    return {"val_dir": str(val_dir), "val_frames": len(names), "held_out_dirs": [str(s) for s in splits],
            "kitti_dir": str(kitti_dir) if real else None, "threads": threads, "openvino": openvino, "rows": rows,
            "not_run": not_run}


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
    lines += _held_out_table(report)
    noisy = [r for r in report["rows"] if r.get("box_noise", {}).get("rms")]
    if noisy:
        lines += ["", "How far each combination moves the reference's boxes on the synthetic split (pairs matched at "
                      "BEV IoU >= 0.5; root mean square of the differences), and the AP40 of the reference's own boxes "
                      "moved by Gaussian noise of that size (5 seeds: lowest, highest; the reference's is "
                      f"{report['rows'][0]['val']['3d_AP40_moderate']:.2f}):", "",
                  "| file | runtime | precision | pairs | x, y, z cm | l, w, h cm | yaw deg | score | mean 3D IoU | "
                  "reference moved alike: AP40 |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in noisy:
            n, rms = r["box_noise"], r["box_noise"]["rms"]
            cm = lambda keys: ", ".join(f"{100 * rms[k]:.1f}" for k in keys)  # noqa: E731
            jittered = r.get("jittered_reference_ap40") or []
            lines.append(f"| {r['file']} | {r['runtime']} | {r['precision']} | {n['pairs']} | {cm('xyz')} | "
                         f"{cm('lwh')} | {np.degrees(rms['yaw']):.2f} | {rms['score']:.4f} | "
                         f"{n['mean_iou_3d']:.3f} | "
                         + (f"{min(jittered):.2f}-{max(jittered):.2f} |" if jittered else "- |"))
        lines += _scaled_noise_table(report, noisy)
    return "\n".join(lines)


def _scaled_noise_table(report: dict, noisy: list[dict]) -> list[str]:
    """The reference's AP40 with its boxes moved by fractions of each combination's noise: lowest-highest over
    the seeds, and how many seeds fall by more than :data:`AP40_TOLERANCE`."""
    rows = [r for r in noisy if r.get("jittered_reference_ap40_scaled") and any(r["box_noise"]["rms"].values())]
    if not rows:
        return []
    reference = report["rows"][0]["val"]["3d_AP40_moderate"]
    scales = list(rows[0]["jittered_reference_ap40_scaled"])
    lines = ["", "The reference's boxes moved by a fraction of each combination's noise (Gaussian, the same seeds): "
                 f"AP40 lowest-highest, and the seeds of {len(rows[0]['jittered_reference_ap40'])} that fall more "
                 f"than {AP40_TOLERANCE:.1f} below the reference's {reference:.2f}:", "",
             "| file | runtime | precision | " + " | ".join(f"{100 * float(s):.0f} % of its noise" for s in scales)
             + " | all of it |", "|---|---|---|" + "---|" * (len(scales) + 1)]
    for r in rows:
        cells = []
        for aps in [r["jittered_reference_ap40_scaled"][s] for s in scales] + [r["jittered_reference_ap40"]]:
            fallen = sum(ap < reference - AP40_TOLERANCE for ap in aps)
            cells.append(f"{min(aps):.2f}-{max(aps):.2f} ({fallen}/{len(aps)})")
        lines.append(f"| {r['file']} | {r['runtime']} | {r['precision']} | " + " | ".join(cells) + " |")
    return lines


def _held_out_table(report: dict) -> list[str]:
    """Car 3-D AP40 per held-out split, their mean and pooled, each with its delta from the reference's."""
    rows = [r for r in report["rows"] if r.get("held_out")]
    if not rows:
        return []
    reference = report["rows"][0]
    ref_mean = float(np.mean([s["3d_AP40_moderate"] for s in reference["held_out"]]))
    ref_pooled = reference["pooled"]["3d_AP40_moderate"]
    splits = reference["held_out"]
    lines = ["", f"Car 3D AP40 @0.7 moderate on each of {len(splits)} held-out synthetic splits (disjoint seeds; "
                 f"{', '.join(str(s['frames']) for s in splits)} frames), their mean, and all "
                 f"{reference['pooled']['frames']} frames pooled as one set; deltas against the reference's:", "",
             "| file | runtime | precision | " + " | ".join(f"`{Path(s['dir']).name}`" for s in splits)
             + " | mean | delta | pooled | delta |",
             "|---|---|---|" + "---|" * (len(splits) + 4)]
    for r in rows:
        aps = [s["3d_AP40_moderate"] for s in r["held_out"]]
        ref_aps = [s["3d_AP40_moderate"] for s in reference["held_out"]]
        mean, pooled = float(np.mean(aps)), r["pooled"]["3d_AP40_moderate"]
        cells = [f"{ap:.2f}" if r is reference else f"{ap:.2f} ({ap - ref:+.2f})" for ap, ref in zip(aps, ref_aps)]
        lines.append(f"| {r['file']} | {r['runtime']} | {r['precision']} | " + " | ".join(cells)
                     + f" | {mean:.2f} | {mean - ref_mean:+.2f} | {pooled:.2f} | {pooled - ref_pooled:+.2f} |")
    return lines
