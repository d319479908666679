"""KITTI object evaluation (AP11 and AP40; 2D bbox, BEV, 3D, AOS) with the official devkit's semantics.

Follows ``evaluate_object.cpp`` of the KITTI devkit: per class and difficulty, ground truth outside the level
(2D height <= 40 / 25 / 25 px, occlusion > 0 / 1 / 2, truncation > 0.15 / 0.3 / 0.5) and neighbouring classes
(Van for Car, Person_sitting for Pedestrian) are ignored rather than counted; detections lower than the level's
minimum height are ignored; detections overlapping a DontCare region (2D intersection over the detection's
area above the class's overlap) are not false positives, for every metric as in the C++ devkit (the Python
port used by OpenPCDet applies this to the 2D metric only); 41 recall-sampled score thresholds;
AP11 averages the interpolated precision at recall 0, 0.1, ..., 1 and AP40 at 1/40, ..., 1.

Overlaps are exact: 2D IoU, BEV IoU of rotated rectangles in the camera's (x, z) plane, 3D IoU as the BEV
overlap times the overlap in height. No CUDA or numba: the matching loops run only over candidate pairs
whose overlap passes the threshold, and each image's result is reused across the thresholds that leave its
detections unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import bev_iou, iou_3d
from .kitti import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, KittiObject, read_labels

__all__ = ["FrameAnnotations", "evaluate", "evaluate_folders", "format_table", "MIN_OVERLAPS", "evaluate_frames",
           "evaluate_pooled", "recall_summary"]

METRICS = ("bbox", "bev", "3d")
NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}
# Per class: (strict, loose) minimum overlaps for (bbox, bev, 3d), as the devkit and its Python port.
MIN_OVERLAPS = {
    "Car": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Pedestrian": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Cyclist": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
    "Van": ((0.7, 0.7, 0.7), (0.7, 0.5, 0.5)),
    "Person_sitting": ((0.5, 0.5, 0.5), (0.5, 0.25, 0.25)),
}
N_SAMPLE_PTS = 41
NO_DETECTION = -1


@dataclass
class FrameAnnotations:
    """One frame's labels as arrays (camera frame). ``score`` is 0 for ground truth."""

    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray  # [n, 4]
    dimensions: np.ndarray  # [n, 3] h, w, l
    location: np.ndarray  # [n, 3]
    rotation_y: np.ndarray
    score: np.ndarray

    @classmethod
    def from_objects(cls, objects: list[KittiObject]) -> "FrameAnnotations":
        n = len(objects)
        return cls(np.array([o.type for o in objects], dtype=object), np.array([o.truncated for o in objects]),
                   np.array([o.occluded for o in objects]), np.array([o.alpha for o in objects]),
                   np.array([o.bbox for o in objects]).reshape(n, 4),
                   np.array([o.dimensions for o in objects]).reshape(n, 3),
                   np.array([o.location for o in objects]).reshape(n, 3),
                   np.array([o.rotation_y for o in objects]),
                   np.array([o.score if o.score is not None else 0.0 for o in objects]))

    def __len__(self) -> int:
        return len(self.name)

    def bev_boxes(self) -> np.ndarray:
        """``[n, 5]``: x, z, l, w, -ry (a rectangle in the camera's ground plane)."""
        h, w, l = self.dimensions.T
        return np.stack([self.location[:, 0], self.location[:, 2], l, w, -self.rotation_y], axis=1)

    def boxes_3d(self) -> np.ndarray:
        """``[n, 7]`` in a z-up frame with the same overlaps: (x, z_cam, -y_cam + h/2, l, w, h, -ry)."""
        h, w, l = self.dimensions.T
        return np.stack([self.location[:, 0], self.location[:, 2], -self.location[:, 1] + h / 2, l, w, h,
                         -self.rotation_y], axis=1)


def _box_overlap_2d(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """2D overlaps ``[len(a), len(b)]``: IoU (criterion -1) or intersection over ``a``'s area (0)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    denominator = area_a[:, None] if criterion == 0 else area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator > 0, inter / denominator, 0.0)


def _overlaps(dt: FrameAnnotations, gt: FrameAnnotations, metric: int) -> np.ndarray:
    if metric == 0:
        return _box_overlap_2d(dt.bbox, gt.bbox)
    if metric == 1:
        return bev_iou(dt.bev_boxes(), gt.bev_boxes())
    return iou_3d(dt.boxes_3d(), gt.boxes_3d())


@dataclass
class _Frame:
    """One frame prepared for one (class, difficulty, metric, overlap)."""

    candidates: list  # per gt: det indices (ascending) with overlap > min_overlap, and their overlaps
    ignored_gt: list
    ignored_det: list
    scores: list
    alpha_gt: list
    alpha_dt: list
    dc_candidates: list  # per DontCare region: det indices with overlap > min_overlap
    rank: list  # rank of each det by descending score: eligible at k means rank < k
    sorted_scores: np.ndarray  # descending
    cache: dict = field(default_factory=dict)


def _clean(gt: FrameAnnotations, dt: FrameAnnotations, cls: str, difficulty: int):
    name = cls.lower()
    ignored_gt = [-1] * len(gt)
    valid_gt = 0
    for i in range(len(gt)):
        gt_name = gt.name[i].lower()
        valid = 1 if gt_name == name else 0 if NEIGHBOUR.get(name) == gt_name else -1
        height = gt.bbox[i, 3] - gt.bbox[i, 1]
        ignore = (gt.occluded[i] > MAX_OCCLUSION[difficulty] or gt.truncated[i] > MAX_TRUNCATION[difficulty]
                  or height <= MIN_HEIGHT[difficulty])
        if valid == 1 and not ignore:
            ignored_gt[i] = 0
            valid_gt += 1
        elif valid == 0 or (ignore and valid == 1):
            ignored_gt[i] = 1
    ignored_det = [-1] * len(dt)
    for j in range(len(dt)):
        height = abs(dt.bbox[j, 3] - dt.bbox[j, 1])
        if height < MIN_HEIGHT[difficulty]:
            ignored_det[j] = 1
        elif dt.name[j].lower() == name:
            ignored_det[j] = 0
    return ignored_gt, ignored_det, valid_gt


def _statistics(frame: _Frame, k: int | None, compute_fp: bool, compute_aos: bool):
    """The devkit's ``computeStatistics`` for one frame, with the ``k`` best-scored detections eligible (all when
    None): (tp, fp, fn, similarity, tp scores)."""
    assigned = set()
    rank, ignored_det = frame.rank, frame.ignored_det
    tp = fn = 0
    scores, similarity_sum = [], 0.0
    for i, (dets, overlaps) in enumerate(frame.candidates):
        ignored_gt = frame.ignored_gt[i]
        if ignored_gt == -1:
            continue
        det_idx, valid, max_overlap, assigned_ignored = -1, NO_DETECTION, 0.0, False
        for j, overlap in zip(dets, overlaps):
            if ignored_det[j] == -1 or j in assigned or (k is not None and rank[j] >= k):
                continue
            if not compute_fp:
                if frame.scores[j] > valid:
                    det_idx, valid = j, frame.scores[j]
            elif (overlap > max_overlap or assigned_ignored) and ignored_det[j] == 0:
                max_overlap, det_idx, valid, assigned_ignored = overlap, j, 1, False
            elif valid == NO_DETECTION and ignored_det[j] == 1:
                det_idx, valid, assigned_ignored = j, 1, True
        if valid == NO_DETECTION:
            if ignored_gt == 0:
                fn += 1
        elif ignored_gt == 1 or ignored_det[det_idx] == 1:
            assigned.add(det_idx)
        else:
            tp += 1
            scores.append(frame.scores[det_idx])
            if compute_aos:
                similarity_sum += (1.0 + math.cos(frame.alpha_gt[i] - frame.alpha_dt[det_idx])) / 2.0
            assigned.add(det_idx)
    fp, similarity = 0, -1.0
    if compute_fp:
        eligible = [j for j in range(len(rank)) if k is None or rank[j] < k]
        fp = sum(1 for j in eligible if ignored_det[j] == 0 and j not in assigned)
        nstuff = 0
        for dets in frame.dc_candidates:
            for j in dets:
                if j in assigned or ignored_det[j] != 0 or (k is not None and rank[j] >= k):
                    continue
                assigned.add(j)
                nstuff += 1
        fp -= nstuff
        if compute_aos and (tp > 0 or fp > 0):
            similarity = similarity_sum
    return tp, fp, fn, similarity, scores


def _thresholds(scores: np.ndarray, num_gt: int) -> np.ndarray:
    """The devkit's ``getThresholds``: score thresholds at (about) 41 evenly spaced recalls."""
    scores = np.sort(scores)[::-1]
    current, out = 0.0, []
    for i, score in enumerate(scores):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(scores) - 1 else left
        if (right - current) < (current - left) and i < len(scores) - 1:
            continue
        out.append(score)
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
    return np.array(out)


class _Prepared:
    """Per-frame work shared by every (class, difficulty, metric, overlap) combination: overlaps per metric,
    cleaning per (class, difficulty), DontCare overlaps."""

    def __init__(self, gts: list[FrameAnnotations], dts: list[FrameAnnotations]):
        self.gts, self.dts = gts, dts
        self._overlaps: dict = {}
        self._clean: dict = {}
        self.dontcare = []
        self.order = []
        for gt, dt in zip(gts, dts):
            boxes = np.array([gt.bbox[i] for i in range(len(gt)) if gt.name[i] == "DontCare"]).reshape(-1, 4)
            self.dontcare.append(_box_overlap_2d(dt.bbox, boxes, criterion=0))
            order = np.argsort(-dt.score, kind="stable")
            rank = np.empty(len(order), dtype=np.int64)
            rank[order] = np.arange(len(order))
            self.order.append((rank.tolist(), dt.score[order].astype(np.float64)))

    def overlaps(self, metric: int) -> list[np.ndarray]:
        if metric not in self._overlaps:
            self._overlaps[metric] = [_overlaps(dt, gt, metric) for gt, dt in zip(self.gts, self.dts)]
        return self._overlaps[metric]

    def clean(self, cls: str, difficulty: int) -> list:
        key = (cls, difficulty)
        if key not in self._clean:
            self._clean[key] = [_clean(gt, dt, cls, difficulty) for gt, dt in zip(self.gts, self.dts)]
        return self._clean[key]


def _evaluate_one(prepared: _Prepared, cls, difficulty, metric, min_overlap):
    """Precision and AOS curves ``[41]`` (or None when no ground truth counts)."""
    frames, total_gt = [], 0
    for f, (overlaps, (ignored_gt, ignored_det, valid)) in enumerate(
            zip(prepared.overlaps(metric), prepared.clean(cls, difficulty))):
        total_gt += valid
        gt, dt = prepared.gts[f], prepared.dts[f]
        candidates = []
        for i in range(len(gt)):
            dets = np.nonzero(overlaps[:, i] > min_overlap)[0]
            candidates.append((dets.tolist(), overlaps[dets, i].tolist()))
        dc = prepared.dontcare[f]
        dc_candidates = [np.nonzero(dc[:, k] > min_overlap)[0].tolist() for k in range(dc.shape[1])]
        rank, sorted_scores = prepared.order[f]
        frames.append(_Frame(candidates, ignored_gt, ignored_det, dt.score.tolist(), gt.alpha.tolist(),
                             dt.alpha.tolist(), dc_candidates, rank, sorted_scores))
    if total_gt == 0:
        return None
    tp_scores = []
    for frame in frames:
        tp_scores += _statistics(frame, None, False, False)[4]
    thresholds = _thresholds(np.array(tp_scores), total_gt)
    stats = np.zeros((len(thresholds), 4))
    compute_aos = metric == 0
    for frame in frames:
        # Detections with score >= t are the k best-scored ones; frames repeat their result for equal k.
        ks = np.searchsorted(-frame.sorted_scores, -thresholds, side="right")
        for t, k in enumerate(ks.tolist()):
            if k not in frame.cache:
                frame.cache[k] = _statistics(frame, k, True, compute_aos)
            tp, fp, fn, similarity, _ = frame.cache[k]
            stats[t, 0] += tp
            stats[t, 1] += fp
            stats[t, 2] += fn
            if similarity != -1:
                stats[t, 3] += similarity
    precision = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS)
    n = len(thresholds)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision[:n] = np.where(stats[:, 0] + stats[:, 1] > 0, stats[:, 0] / (stats[:, 0] + stats[:, 1]), 0)
        aos[:n] = np.where(stats[:, 0] + stats[:, 1] > 0, stats[:, 3] / (stats[:, 0] + stats[:, 1]), 0)
    for i in range(n):
        precision[i] = precision[i:n].max()
        aos[i] = aos[i:n].max()
    return precision, aos


def _ap11(curve: np.ndarray) -> float:
    return float(curve[::4].sum() / 11 * 100)


def _ap40(curve: np.ndarray) -> float:
    return float(curve[1:].sum() / 40 * 100)


def evaluate(gts: list[FrameAnnotations], dts: list[FrameAnnotations], classes=("Car",)) -> dict:
    """AP per class, overlap set ("strict" / "loose"), metric (bbox, bev, 3d, aos), interpolation (AP11 / AP40)
    and difficulty: ``result[cls][overlap_set][metric][ap] = [easy, moderate, hard]`` (nan: no ground truth)."""
    if len(gts) != len(dts):
        raise ValueError(f"{len(gts)} ground-truth frames but {len(dts)} prediction frames")
    results: dict = {}
    prepared = _Prepared(gts, dts)
    for cls in classes:
        if cls not in MIN_OVERLAPS:
            raise ValueError(f"no overlap thresholds for class {cls!r}; choose from {sorted(MIN_OVERLAPS)}")
        results[cls] = {}
        for set_name, overlaps in zip(("strict", "loose"), MIN_OVERLAPS[cls]):
            entry = {"overlaps": list(overlaps)}
            for metric, name in enumerate(METRICS):
                for ap in ("AP11", "AP40"):
                    entry.setdefault(name, {})[ap] = []
                    if metric == 0:
                        entry.setdefault("aos", {})[ap] = []
                for difficulty in range(3):
                    curves = _evaluate_one(prepared, cls, difficulty, metric, overlaps[metric])
                    for ap, fn in (("AP11", _ap11), ("AP40", _ap40)):
                        entry[name][ap].append(math.nan if curves is None else fn(curves[0]))
                        if metric == 0:
                            entry["aos"][ap].append(math.nan if curves is None else fn(curves[1]))
            results[cls][set_name] = entry
    return results


def format_table(results: dict) -> str:
    """The familiar KITTI printout."""
    lines = []
    for cls, sets in results.items():
        for ap, label in (("AP11", "AP"), ("AP40", "AP_R40")):
            for entry in sets.values():
                o = entry["overlaps"]
                lines.append(f"{cls} {label}@{o[0]:.2f}, {o[1]:.2f}, {o[2]:.2f}:  (Easy, Moderate, Hard)")
                for metric in ("bbox", "bev", "3d", "aos"):
                    values = ", ".join("  n/a" if math.isnan(v) else f"{v:.4f}" for v in entry[metric][ap])
                    lines.append(f"{metric:<4} AP:{values}")
    return "\n".join(lines)


def _read_folder(folder: Path, frames: list[str]) -> list[FrameAnnotations]:
    out = []
    for frame in frames:
        path = folder / f"{frame}.txt"
        out.append(FrameAnnotations.from_objects(read_labels(path) if path.exists() else []))
    return out


def evaluate_folders(gt_dir: str | Path, pred_dir: str | Path, classes=("Car",),
                     frames: list[str] | None = None) -> dict:
    """Ground truth ``gt_dir/label_2/*.txt`` (or ``gt_dir/*.txt``) against predictions ``pred_dir/*.txt``
    (KITTI label files with a score). A frame without a prediction file has no detections."""
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    labels = gt_dir / "label_2" if (gt_dir / "label_2").is_dir() else gt_dir
    frames = frames or sorted(p.stem for p in labels.glob("*.txt"))
    if not frames:
        raise FileNotFoundError(f"no label files under {labels}")
    return evaluate(_read_folder(labels, frames), _read_folder(pred_dir, frames), classes)


def evaluate_frames(root: str | Path, predictions: dict, frames: list[str], class_names) -> dict:
    """Evaluate LiDAR-frame predictions ``{frame: (boxes [M, 7], scores [M], labels [M])}`` against a
    KITTI-format folder's labels; returns Car (first class) BEV and 3-D AP40 at the strict overlap, Moderate, and
    the plain count of :func:`recall_summary` (``recall``: found, total, false positives)."""
    return evaluate_pooled([(root, predictions, frames)], class_names)


def evaluate_pooled(splits: list[tuple], class_names) -> dict:
    """:func:`evaluate_frames` over several KITTI-format folders' frames taken as one set: ``splits`` is
    ``[(root, predictions, frames)]``, each as :func:`evaluate_frames` takes them. One AP over the pooled frames,
    not a mean of the folders' APs."""
    from .labels import lidar_predictions_to_objects
    from .kitti import Calibration

    gts, dts = [], []
    for root, predictions, frames in splits:
        root = Path(root)
        for frame in frames:
            calib = Calibration.from_file(root / "calib" / f"{frame}.txt")
            boxes, scores, labels = predictions[frame]
            gts.append(FrameAnnotations.from_objects(read_labels(root / "label_2" / f"{frame}.txt")))
            dts.append(FrameAnnotations.from_objects(lidar_predictions_to_objects(boxes, scores, labels,
                                                                                  class_names, calib)))
    cls = class_names[0]
    result = evaluate(gts, dts, (cls,))[cls]["strict"]
    recall = recall_summary(gts, dts, cls)
    return {"bev_AP40_moderate": result["bev"]["AP40"][1], "3d_AP40_moderate": result["3d"]["AP40"][1],
            "3d_AP40": result["3d"]["AP40"],
            "recall": {k: recall[k] for k in ("found", "total", "false_positives", "min_iou")}}


def recall_summary(gts: list[FrameAnnotations], dts: list[FrameAnnotations], cls: str = "Car",
                   min_iou: float = 0.5, similar=("Van", "Truck", "DontCare")) -> dict:
    """A plain count, not a benchmark metric: how many ``cls`` boxes (any difficulty) a detection overlaps with
    BEV IoU >= ``min_iou`` (each detection matches at most one box, best score first), and how many detections
    match neither such a box nor one of the ``similar`` classes (BEV IoU >= 0.3 with a Van or Truck, or 2D overlap
    with a DontCare region). ``cars``: each ``cls`` box, ``{"frame": position in gts, "index": in its frame,
    "found": bool, "score": of the detection that found it, or None}``. ``detections``: each ``cls`` detection,
    ``{"frame", "score", "outcome"}``, outcome ``"car"`` (it found one), ``"similar"`` (neither counted nor
    false) or ``"false"``."""
    found = total = false_positives = 0
    cars: list[dict] = []
    outcomes: list[dict] = []
    for position, (gt, dt) in enumerate(zip(gts, dts)):
        targets = [i for i in range(len(gt)) if gt.name[i] == cls]
        others = [i for i in range(len(gt)) if gt.name[i] in similar and gt.name[i] != "DontCare"]
        care = np.array([gt.bbox[i] for i in range(len(gt)) if gt.name[i] == "DontCare"]).reshape(-1, 4)
        detections = [j for j in np.argsort(-dt.score) if dt.name[j] == cls]
        total += len(targets)
        iou = bev_iou(dt.bev_boxes(), gt.bev_boxes()) if len(dt) and len(gt) else np.zeros((len(dt), len(gt)))
        in_care = _box_overlap_2d(dt.bbox, care, 0).max(axis=1) > 0.5 if len(care) and len(dt) else \
            np.zeros(len(dt), bool)
        taken: dict[int, float] = {}
        for j in detections:
            candidates = [i for i in targets if i not in taken and iou[j, i] >= min_iou]
            if candidates:
                taken[max(candidates, key=lambda i: iou[j, i])] = float(dt.score[j])
                outcome = "car"
            elif not (others and iou[j, others].max() >= 0.3) and not in_care[j]:
                false_positives += 1
                outcome = "false"
            else:
                outcome = "similar"
            outcomes.append({"frame": position, "score": float(dt.score[j]), "outcome": outcome})
        found += len(taken)
        cars += [{"frame": position, "index": i, "found": i in taken, "score": taken.get(i)} for i in targets]
    return {"class": cls, "found": found, "total": total, "false_positives": false_positives, "min_iou": min_iou,
            "cars": cars, "detections": outcomes}
