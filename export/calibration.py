"""The score map and the operating threshold chosen by cross-validation over real frames and a synthetic split, and
the reliability curve (predicted score against measured precision) that shows what a score means.

A focal-loss classifier's scores need not read as probabilities, and this model's are under-confident (the
reliability curve in ``docs/model-card.md`` shows by how much), so a score is first mapped by Platt scaling
(:func:`fit_score_calibration`) to the share of detections at that score that are cars; the map is monotone and
changes no ranking.

Real labelled frames are few (``../shared/data/kitti_adapt``: 4 frames), and the model is fine-tuned on them, so
they are scored out of fold: each frame by a model trained without it (:class:`RealFold`: a file and the frames it
never saw). The map is fitted on both, and the threshold (on the calibrated scale) maximises the mean of two F1
scores of :func:`tadp.core.evaluation.recall_summary`'s counts (cars found at BEV IoU >= 0.5 against false
positives): on the synthetic split, scored by the final file, and on the pooled out-of-fold real frames. Each fold's
estimate repeats both choices without that fold's frames and measures them on it, so the figure the user reads for
unseen real frames is itself unseen; the real reliability curve is drawn from those cross-fitted scores.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.evaluation import FrameAnnotations, recall_summary
from tadp.core.kitti import Calibration, read_labels, read_points
from tadp.core.labels import lidar_predictions_to_objects
from tadp.core.pipeline import ScoreCalibration, postprocess
from tadp.core.points import prepare_points

from .threshold import f1_score, threshold_sweep

__all__ = ["RealFold", "ScoredSplit", "score_split", "sweep", "reliability", "calibrate", "fit_score_calibration",
           "RELIABILITY_BINS"]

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

    def mapped(self, calibration: ScoreCalibration) -> "ScoredSplit":
        """The same detections with calibrated scores (and the graph's threshold mapped too)."""
        return ScoredSplit(self.gts, [(b, calibration(s), lab) for b, s, lab in self.detections], self.calibs,
                           self.class_names, float(calibration(np.array([self.graph_threshold]))[0]))

    def outcomes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(scores [D], found_a_car [D] bool)`` of the detections counted by the evaluation (those on similar
        classes or DontCare regions left out)."""
        rows = [o for o in recall_summary(self.gts, self.at(self.graph_threshold), self.class_names[0])["detections"]
                if o["outcome"] != "similar"]
        return (np.array([o["score"] for o in rows], np.float64), np.array([o["outcome"] == "car" for o in rows]))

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
    post = detector.metadata.raw_post  # the graph's own scores: a file calibrated before is scored afresh
    split = ScoredSplit([], [], [], tuple(post.class_names), post.score_threshold)
    for name in names:
        cloud, _ = prepare_points(read_points(root / "velodyne" / f"{name}.bin"), detector.metadata.columns)
        boxes, scores, labels = postprocess(*(np.asarray(a) for a in detector.raw(cloud)), post,
                                            score_threshold=post.score_threshold)
        split.detections.append((boxes[:, :7], scores, labels))
        split.gts.append(FrameAnnotations.from_objects(read_labels(root / "label_2" / f"{name}.txt")))
        split.calibs.append(Calibration.from_file(root / "calib" / f"{name}.txt"))
    return split


def _counts(split: ScoredSplit, threshold: float) -> dict:
    return sweep(split, np.array([threshold]))[0]


def sweep(split: ScoredSplit, candidates: np.ndarray) -> list[dict]:
    """For each candidate threshold: found, total, false positives, frames and F1
    (:func:`tadp.export.threshold.threshold_sweep` on the split)."""
    rows = threshold_sweep(split.gts, split.detections, split.class_names, split.calibs, candidates)
    return [{**r, "frames": len(split.gts), "f1": round(r["f1"], 4)} for r in rows]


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


def fit_score_calibration(splits: list[ScoredSplit], ridge: float = 1e-2, iterations: int = 50) -> ScoreCalibration:
    """Platt scaling fitted by Newton's method: ``slope, offset`` minimising the log loss of "found a car" given
    ``slope * logit(score) + offset``, each split's detections weighted to one split's worth (so a few real frames
    count as much as many synthetic ones), with a small ``ridge`` pull towards the identity (slope 1, offset 0)
    that keeps a separable split finite."""
    xs, ys, ws = [], [], []
    for split in splits:
        scores, found = split.outcomes()
        if len(scores) == 0:
            continue
        scores = np.clip(scores, 1e-6, 1 - 1e-6)
        xs.append(np.log(scores / (1 - scores)))
        ys.append(found.astype(np.float64))
        ws.append(np.full(len(scores), 1.0 / len(scores)))
    if not xs:
        return ScoreCalibration(1.0, 0.0)
    x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
    features = np.stack([x, np.ones_like(x)], 1)
    theta = np.array([1.0, 0.0])
    prior = np.array([1.0, 0.0])
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-features @ theta))
        gradient = features.T @ (w * (p - y)) + ridge * (theta - prior)
        hessian = (features * (w * p * (1 - p))[:, None]).T @ features + ridge * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        theta = theta - step
        if np.abs(step).max() < 1e-10:
            break
    return ScoreCalibration(float(theta[0]), float(theta[1]))


def calibrate(onnx_path: str | Path, synthetic: str | Path, folds: list[RealFold], synthetic_frames: int | None = None,
              threads: int = 2, step: float = 0.025) -> tuple[dict, dict]:
    """The score map and the operating threshold of ``onnx_path``, and the evidence for them (see the module
    docstring): ``(threshold record, score calibration record)``, as
    :func:`tadp.export.threshold.write_operating_threshold` writes them into the file. The threshold is on the
    calibrated scale."""
    if not folds:
        raise ValueError("calibrate needs at least one real fold (a file and the frames it was trained without)")
    seen = [f for fold in folds for f in fold.frames]
    if len(set(seen)) != len(seen):
        raise ValueError(f"a real frame is held out by more than one fold: {sorted(seen)}")
    synthetic = Path(synthetic)
    names = sorted(p.stem for p in (synthetic / "velodyne").glob("*.bin"))[:synthetic_frames]
    synth = score_split(onnx_path, synthetic, names, threads)
    parts = [score_split(fold.onnx, fold.root, list(fold.frames), threads) for fold in folds]
    def candidates_for(mapping: ScoreCalibration) -> np.ndarray:
        """The graph's own threshold on the calibrated scale (nothing scores below it), then a grid above it."""
        floor = round(float(mapping(np.array([synth.graph_threshold]))[0]), 4)
        grid = np.round(np.arange(0.05, 0.951, step), 4)
        return np.concatenate([[floor], grid[grid > floor]])

    def fitted(real_parts: list[ScoredSplit]) -> ScoreCalibration:
        return fit_score_calibration([synth, sum(real_parts[1:], real_parts[0])] if real_parts else [synth])

    mapping = fitted(parts)
    candidates = candidates_for(mapping)
    synth_rows = sweep(synth.mapped(mapping), candidates)
    pooled = _pool([sweep(part.mapped(mapping), candidates) for part in parts])
    best = _choose(synth_rows, pooled)
    # Each fold: the map and the threshold chosen without it, measured on it.
    estimates, held_out = [], []
    for k, fold in enumerate(folds):
        others = [part for j, part in enumerate(parts) if j != k]
        mapping_k = fitted(others)
        candidates_k = candidates_for(mapping_k)
        synth_k = sweep(synth.mapped(mapping_k), candidates_k)
        others_rows = _pool([sweep(part.mapped(mapping_k), candidates_k) for part in others]) if others else None
        chosen = _choose(synth_k, others_rows) if others_rows else int(np.argmax([r["f1"] for r in synth_k]))
        here = parts[k].mapped(mapping_k)
        counts = _counts(here, candidates_k[chosen])
        estimates.append({"held_out": list(fold.frames), "threshold": float(candidates_k[chosen]),
                          "slope": round(mapping_k.slope, 4), "offset": round(mapping_k.offset, 4),
                          **{key: counts[key] for key in ("found", "total", "false_positives", "frames")},
                          "found_scores": _found_scores(here, candidates_k[chosen])})
        held_out.append(here)
    real = sum(parts[1:], parts[0])
    cross_fitted = sum(held_out[1:], held_out[0])
    source = (f"{synthetic.name} ({len(names)} synthetic frames) and {len(seen)} real frames of "
              f"{Path(folds[0].root).name} scored out of fold ({len(folds)} folds)")
    threshold = {"value": float(candidates[best]), "chosen_on": source,
                 "metric": "mean of the F1 of cars found at BEV IoU >= 0.5 against false positives on the synthetic "
                           "split and on the pooled out-of-fold real frames, on the calibrated scale",
                 "at_value": {"synthetic": synth_rows[best], "real_out_of_fold": pooled[best]},
                 "cross_validation": estimates,
                 "folds": [{"frames": list(f.frames), "file": f.onnx.name, "sha256": _sha256(Path(f.onnx))}
                           for f in folds],
                 "reliability": {"synthetic": reliability(synth.mapped(mapping)),
                                 "real_out_of_fold": reliability(cross_fitted),
                                 "synthetic_uncalibrated": reliability(synth),
                                 "real_out_of_fold_uncalibrated": reliability(real)},
                 "graph_threshold": synth.graph_threshold}
    score_map = {"kind": "platt", "slope": mapping.slope, "offset": mapping.offset, "fitted_on": source,
                 "formula": "sigmoid(slope * logit(score) + offset)"}
    return threshold, score_map


def _found_scores(split: ScoredSplit, threshold: float) -> list[float]:
    """The scores of the detections that found a car at ``threshold``."""
    summary = recall_summary(split.gts, split.at(threshold), split.class_names[0])
    return sorted(round(c["score"], 4) for c in summary["cars"] if c["found"])


def _pool(parts: list[list[dict]]) -> list[dict]:
    """Per candidate, the counts of several splits added, and their F1."""
    pooled = []
    for rows in zip(*parts):
        found, total, fp = (sum(r[k] for r in rows) for k in ("found", "total", "false_positives"))
        f1 = f1_score(found, total, fp)
        pooled.append({"threshold": rows[0]["threshold"], "found": found, "total": total, "false_positives": fp,
                       "frames": sum(r["frames"] for r in rows), "f1": round(f1, 4)})
    return pooled
