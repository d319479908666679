"""The operating threshold chosen by cross-validation over real frames and a synthetic split, and the reliability
curve (predicted score against measured precision) that shows what a score means.

Real labelled frames are few (``../shared/data/kitti_adapt``: 4 frames), and the model is fine-tuned on them, so
they are scored out of fold: each frame by a model trained without it (:class:`RealFold`: a file and the frames it
never saw). The threshold maximises the mean of two F1 scores of :func:`tadp.core.evaluation.recall_summary`'s
counts (cars found at BEV IoU >= 0.5 against false positives): on the synthetic split, scored by the final file,
and on the pooled out-of-fold real frames. Each fold's estimate repeats the choice without that fold's frames and
measures it on them, so the figure the user reads for the threshold on unseen real frames is itself unseen.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.evaluation import FrameAnnotations, recall_summary
from tadp.core.kitti import Calibration, read_labels, read_points
from tadp.core.labels import lidar_predictions_to_objects

__all__ = ["RealFold", "ScoredSplit", "score_split", "sweep", "reliability", "calibrate", "RELIABILITY_BINS"]

RELIABILITY_BINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


@dataclass(frozen=True)
class RealFold:
    """``onnx``, a file exported from a model trained without ``frames`` of the folder ``root``."""

    onnx: Path
    root: Path
    frames: tuple[str, ...]


@dataclass
class ScoredSplit:
    """Detections of one file on frames of one folder, at the graph's own (low) threshold, with what the
    evaluation needs: ground truth and calibration per frame; ``class_names`` of the file."""

    gts: list[FrameAnnotations]
    detections: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    calibs: list[Calibration]
    class_names: tuple[str, ...]
    graph_threshold: float

    def __add__(self, other: "ScoredSplit") -> "ScoredSplit":
        return ScoredSplit(self.gts + other.gts, self.detections + other.detections, self.calibs + other.calibs,
                           self.class_names, min(self.graph_threshold, other.graph_threshold))

    def at(self, threshold: float) -> list[FrameAnnotations]:
        """The detections that pass ``threshold``, as evaluated annotations (boxes outside image 2 left out)."""
        out = []
        for (boxes, scores, labels), calib in zip(self.detections, self.calibs):
            keep = scores >= threshold
            out.append(FrameAnnotations.from_objects(lidar_predictions_to_objects(
                boxes[keep], scores[keep], labels[keep], self.class_names, calib)))
        return out


def score_split(onnx_path: str | Path, root: str | Path, frames: list[str] | None = None,
                threads: int = 2) -> ScoredSplit:
    """Run the file on ``frames`` of the KITTI-format folder ``root`` (all when None), whole sweeps as a user sends
    them, at the graph's threshold."""
    from tadp.runtime.detector import Detector

    root = Path(root)
    names = frames if frames is not None else sorted(p.stem for p in (root / "velodyne").glob("*.bin"))
    if not names:
        raise FileNotFoundError(f"no velodyne/*.bin under {root}")
    detector = Detector(onnx_path, threads=threads)
    post = detector.post
    split = ScoredSplit([], [], [], tuple(post.class_names), post.score_threshold)
    for name in names:
        result = detector.detect(read_points(root / "velodyne" / f"{name}.bin"), score_threshold=post.score_threshold)
        split.detections.append((result.array[:, :7], result.scores, result.labels))
        split.gts.append(FrameAnnotations.from_objects(read_labels(root / "label_2" / f"{name}.txt")))
        split.calibs.append(Calibration.from_file(root / "calib" / f"{name}.txt"))
    return split


def _counts(split: ScoredSplit, threshold: float) -> dict:
    r = recall_summary(split.gts, split.at(threshold), split.class_names[0])
    f1 = 2 * r["found"] / max(2 * r["found"] + r["false_positives"] + r["total"] - r["found"], 1)
    return {"threshold": round(float(threshold), 4), "found": r["found"], "total": r["total"],
            "false_positives": r["false_positives"], "frames": len(split.gts), "f1": round(f1, 4)}


def sweep(split: ScoredSplit, candidates: np.ndarray) -> list[dict]:
    """For each candidate threshold: found, total, false positives, frames and F1."""
    return [_counts(split, t) for t in candidates]


def _choose(synthetic: list[dict], real: list[dict]) -> int:
    """Index of the candidate with the best mean F1 (ties: the lower threshold)."""
    means = [(s["f1"] + r["f1"]) / 2 for s, r in zip(synthetic, real)]
    return int(np.argmax(means))


def reliability(split: ScoredSplit, bins=RELIABILITY_BINS) -> list[dict]:
    """Per score bin ``[lo, hi)``: detections in it and the share that found a labelled car (precision);
    detections on similar classes or DontCare regions count as neither."""
    outcomes = recall_summary(split.gts, split.at(split.graph_threshold), split.class_names[0])["detections"]
    rows = []
    edges = (split.graph_threshold,) + tuple(b for b in bins if b > split.graph_threshold)
    for lo, hi in zip(edges[:-1], edges[1:]):
        last = hi >= bins[-1]
        inside = [o for o in outcomes if lo <= o["score"] < hi or (last and o["score"] >= hi)]
        counted = [o for o in inside if o["outcome"] != "similar"]
        cars = sum(o["outcome"] == "car" for o in counted)
        rows.append({"low": round(lo, 4), "high": round(hi, 4), "detections": len(counted), "cars": cars,
                     "precision": round(cars / len(counted), 4) if counted else None})
    return rows


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def calibrate(onnx_path: str | Path, synthetic: str | Path, folds: list[RealFold], synthetic_frames: int | None = None,
              threads: int = 2, step: float = 0.025) -> dict:
    """The operating threshold of ``onnx_path`` and the evidence for it (see the module docstring): the record
    :func:`tadp.export.threshold.write_operating_threshold` writes into the file."""
    if not folds:
        raise ValueError("calibrate needs at least one real fold (a file and the frames it was trained without)")
    seen = [f for fold in folds for f in fold.frames]
    if len(set(seen)) != len(seen):
        raise ValueError(f"a real frame is held out by more than one fold: {sorted(seen)}")
    synthetic = Path(synthetic)
    names = sorted(p.stem for p in (synthetic / "velodyne").glob("*.bin"))[:synthetic_frames]
    synth = score_split(onnx_path, synthetic, names, threads)
    real_parts = [score_split(fold.onnx, fold.root, list(fold.frames), threads) for fold in folds]
    candidates = np.round(np.arange(max(synth.graph_threshold, 0.05), 0.951, step), 4)
    synth_rows = sweep(synth, candidates)
    part_rows = [sweep(part, candidates) for part in real_parts]
    pooled = _pool(part_rows)
    best = _choose(synth_rows, pooled)
    estimates = []
    for k, fold in enumerate(folds):
        others = _pool([rows for j, rows in enumerate(part_rows) if j != k]) if len(folds) > 1 else None
        chosen = _choose(synth_rows, others) if others else int(np.argmax([r["f1"] for r in synth_rows]))
        estimates.append({"held_out": list(fold.frames), "threshold": float(candidates[chosen]),
                          **{key: part_rows[k][chosen][key] for key in ("found", "total", "false_positives",
                                                                        "frames")}})
    real = sum(real_parts[1:], real_parts[0])
    return {"value": float(candidates[best]),
            "chosen_on": f"{synthetic} ({len(names)} synthetic frames) and {len(seen)} real frames of "
                         f"{folds[0].root} scored out of fold ({len(folds)} folds)",
            "metric": "mean of the F1 of cars found at BEV IoU >= 0.5 against false positives on the synthetic "
                      "split and on the pooled out-of-fold real frames",
            "at_value": {"synthetic": synth_rows[best], "real_out_of_fold": pooled[best]},
            "cross_validation": estimates,
            "folds": [{"frames": list(f.frames), "file": f.onnx.name, "sha256": _sha256(Path(f.onnx))} for f in folds],
            "reliability": {"synthetic": reliability(synth), "real_out_of_fold": reliability(real)},
            "graph_threshold": synth.graph_threshold}


def _pool(parts: list[list[dict]]) -> list[dict]:
    """Per candidate, the counts of several splits added, and their F1."""
    pooled = []
    for rows in zip(*parts):
        found, total, fp = (sum(r[k] for r in rows) for k in ("found", "total", "false_positives"))
        f1 = 2 * found / max(2 * found + fp + total - found, 1)
        pooled.append({"threshold": rows[0]["threshold"], "found": found, "total": total, "false_positives": fp,
                       "frames": sum(r["frames"] for r in rows), "f1": round(f1, 4)})
    return pooled
