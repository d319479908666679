"""KITTI evaluation against hand-computed AP on tiny sets and against the devkit's behaviour on real labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tadp.core.evaluation import FrameAnnotations, evaluate, evaluate_folders, format_table
from tadp.core.kitti import KittiObject, read_labels, write_labels
from support import FRAMES


def car(x, z, score=None, name="Car", ry=0.0, height_px=60.0, occluded=0, truncated=0.0, bbox=None):
    left = 100 + 10 * x
    bbox = np.array(bbox if bbox is not None else [left, 150, left + 80, 150 + height_px], dtype=float)
    return KittiObject(name, truncated, occluded, ry - math.atan2(x, z), bbox, np.array([1.5, 1.6, 3.9]),
                       np.array([x, 1.6, z]), ry, score)


def frames(*lists):
    return [FrameAnnotations.from_objects(objs) for objs in lists]


def many_cars(count):
    """``count`` frames with one clearly visible car each (>= 41 gt, so the 41-point sampling is complete)."""
    return [[car(2.0, 20.0)] for _ in range(count)]


def ap(result, metric="3d", kind="AP40", level=1, cls="Car", overlaps="strict"):
    return result[cls][overlaps][metric][kind][level]


def test_perfect_detector_gives_100():
    gt = many_cars(50)
    dt = [[car(2.0, 20.0, score=0.9 - 0.001 * i)] for i in range(50)]
    result = evaluate(frames(*gt), frames(*dt))
    for metric in ("bbox", "bev", "3d", "aos"):
        for kind in ("AP11", "AP40"):
            assert ap(result, metric, kind, level=0) == pytest.approx(100.0)


def test_one_false_positive_above_every_true_positive():
    """All 50 cars found, plus one false positive scored above them all, in another frame: precision at recall
    r is 50r / (50r + 1); the devkit samples 41 thresholds, so AP40 = mean over i=1..40 of p at the i-th."""
    gt = many_cars(50)
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i)] for i in range(50)]
    dt[0].append(car(-8.0, 40.0, score=0.99))  # matches nothing
    result = evaluate(frames(*gt), frames(*dt))
    # Thresholds: the devkit keeps tp scores at recalls 1/50, 2/50, ... as it walks; compute its samples by hand.
    current, kept = 0.0, []
    for i in range(50):
        left, right = (i + 1) / 50, (i + 2) / 50 if i < 49 else (i + 1) / 50
        if (right - current) < (current - left) and i < 49:
            continue
        kept.append(i + 1)
        current += 1 / 40
    precision = [k / (k + 1) for k in kept] + [0.0] * (41 - len(kept))
    precision = [max(precision[i:]) for i in range(41)]
    assert ap(result, "bev", "AP40", level=0) == pytest.approx(sum(precision[1:]) / 40 * 100)
    assert ap(result, "bev", "AP11", level=0) == pytest.approx(sum(precision[::4]) / 11 * 100)


def test_detections_in_dontcare_are_not_false_positives():
    gt = [objs + [car(-8.0, 40.0, name="DontCare", bbox=[400, 150, 480, 210])] for objs in many_cars(50)]
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i), car(-8.0, 40.0, score=0.9, bbox=[400, 150, 480, 210])]
          for i in range(50)]
    result = evaluate(frames(*gt), frames(*dt))
    for metric in ("bbox", "bev", "3d"):
        assert ap(result, metric, "AP40", level=0) == pytest.approx(100.0)
    # Without the DontCare region the same detections are false positives.
    plain = evaluate(frames(*many_cars(50)), frames(*dt))
    assert ap(plain, "3d", "AP40", level=0) < 60


def test_van_detected_as_car_is_ignored_not_false():
    gt = [objs + [car(-8.0, 40.0, name="Van")] for objs in many_cars(50)]
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i), car(-8.0, 40.0, score=0.9)] for i in range(50)]
    assert ap(evaluate(frames(*gt), frames(*dt)), "3d", "AP40", level=0) == pytest.approx(100.0)
    # A Van missed is not a false negative either.
    assert ap(evaluate(frames(*gt), frames(*[[d[0]] for d in dt])), "3d", "AP40", level=0) == pytest.approx(100.0)


def test_difficulty_filters_and_small_detections():
    # Heavily occluded cars (level 2) count only for Hard; a Hard-only set has no Easy/Moderate ground truth.
    gt = [[car(2.0, 20.0, occluded=2)] for _ in range(50)]
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i)] for i in range(50)]
    result = evaluate(frames(*gt), frames(*dt))
    assert math.isnan(ap(result, level=0)) and math.isnan(ap(result, level=1))
    assert ap(result, level=2) == pytest.approx(100.0)
    # Detections under 25 px are ignored at every level: they are neither true nor false positives.
    small = [[car(2.0, 20.0, score=0.5 - 0.001 * i), car(-8.0, 40.0, score=0.9, height_px=20)] for i in range(50)]
    assert ap(evaluate(frames(*gt), frames(*small)), level=2) == pytest.approx(100.0)


def test_orientation_similarity():
    gt = many_cars(50)
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i, ry=math.pi)] for i in range(50)]  # same box, opposite heading
    result = evaluate(frames(*gt), frames(*dt))
    assert ap(result, "bev", "AP40", level=0) == pytest.approx(100.0)  # a half-turn is the same rectangle
    assert ap(result, "aos", "AP40", level=0) == pytest.approx(0.0, abs=1e-9)  # (1 + cos(pi)) / 2 = 0


def _scored_labels(kitti_dir, out, copies):
    frames_out = []
    for copy in range(copies):
        for frame in FRAMES:
            objects = read_labels(kitti_dir / "label_2" / f"{frame}.txt")
            for i, o in enumerate(objects):
                o.score = 0.9 - 0.01 * i - 0.0001 * copy
            name = f"{copy:02d}{frame}"
            write_labels(out / "pred" / f"{name}.txt", [o for o in objects if o.type != "DontCare"])
            write_labels(out / "gt" / f"{name}.txt", read_labels(kitti_dir / "label_2" / f"{frame}.txt"))
            frames_out.append(name)
    return frames_out


def test_real_labels_against_themselves(kitti_dir, tmp_path):
    """With >= 41 counted cars per level (the 7 frames' labels repeated), the devkit gives 100; with fewer it
    gives the truncated sampling: N thresholds, so AP11 = ceil(N / 4) / 11 and AP40 = (N - 1) / 40."""
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    _scored_labels(kitti_dir, tmp_path, copies=41)
    result = evaluate_folders(tmp_path / "gt", tmp_path / "pred", ("Car", "Pedestrian"))
    for level in range(3):
        for metric in ("bbox", "bev", "3d", "aos"):
            for kind in ("AP11", "AP40"):
                assert ap(result, metric, kind, level) == pytest.approx(100.0), (metric, kind, level)
    assert "Car AP@0.70, 0.70, 0.70" in format_table(result)
    small = evaluate_folders(tmp_path / "gt", tmp_path / "pred", ("Pedestrian",),
                             frames=sorted(p.stem for p in (tmp_path / "gt").glob("*.txt"))[:7 * 10])
    # One Easy pedestrian in each of frames 000000 and 000005, in 10 copies: N = 20 < 41.
    n = 2 * 10
    assert ap(small, "3d", "AP40", 0, "Pedestrian") == pytest.approx((n - 1) / 40 * 100)
    assert ap(small, "3d", "AP11", 0, "Pedestrian") == pytest.approx(math.ceil(n / 4) / 11 * 100)


def test_validation_split_size_runs_under_a_minute():
    import time

    rng = np.random.default_rng(0)
    gts, dts = [], []
    for _ in range(3769):
        gt_objs, dt_objs = [], []
        for k in range(rng.integers(1, 6)):
            x, z = rng.uniform(-15, 15), rng.uniform(5, 60)
            gt_objs.append(car(x, z, ry=rng.uniform(-3, 3), occluded=int(rng.integers(0, 3))))
        for o in gt_objs:
            if rng.random() < 0.85:
                jitter = car(o.location[0] + rng.normal(0, 0.2), o.location[2] + rng.normal(0, 0.2),
                             score=rng.uniform(0.3, 1), ry=o.rotation_y + rng.normal(0, 0.1))
                dt_objs.append(jitter)
        for _ in range(rng.integers(3, 8)):
            dt_objs.append(car(rng.uniform(-15, 15), rng.uniform(5, 60), score=rng.uniform(0, 0.6)))
        gts.append(gt_objs)
        dts.append(dt_objs)
    assert sum(map(len, dts)) > 25000
    start = time.perf_counter()
    result = evaluate(frames(*gts), frames(*dts))
    elapsed = time.perf_counter() - start
    assert 0 < ap(result, "3d", "AP40", level=1) < 100
    print(f"3769 frames, {sum(map(len, dts))} predictions: {elapsed:.1f} s")
    assert elapsed < 60


def test_recall_summary_counts():
    from tadp.core.evaluation import recall_summary

    gt = frames([car(2.0, 20.0), car(-8.0, 40.0), car(5.0, 30.0, name="Van")])
    dt = frames([car(2.0, 20.0, score=0.9), car(2.1, 20.0, score=0.8), car(5.0, 30.0, score=0.7),
                 car(9.0, 50.0, score=0.6)])
    # the first finds car 1; its twin finds nothing left (false positive); the one on the Van is ignored; the
    # last is far from everything (false positive); car 2 is missed.
    assert recall_summary(gt, dt) == {"class": "Car", "found": 1, "total": 2, "false_positives": 2, "min_iou": 0.5,
                                      "cars": [{"frame": 0, "index": 0, "found": True, "score": 0.9},
                                               {"frame": 0, "index": 1, "found": False, "score": None}],
                                      "detections": [{"frame": 0, "score": 0.9, "outcome": "car"},
                                                     {"frame": 0, "score": 0.8, "outcome": "false"},
                                                     {"frame": 0, "score": 0.7, "outcome": "similar"},
                                                     {"frame": 0, "score": 0.6, "outcome": "false"}]}


# The devkit's difficulty rules, each at its threshold: a ground-truth car on the boundary value and one just past
# it. 50 detected ordinary cars plus the one test car, left undetected: counted, it is a false negative (recall at
# most 50/51, AP40 97.5 instead of 100); outside the level, it is ignored and AP40 stays 100.
LEVEL_CASES = [
    # (level, property, value, counted at that level)
    (0, "height_px", 40.0, False), (0, "height_px", 40.01, True),
    (1, "height_px", 25.0, False), (1, "height_px", 25.01, True),
    (2, "height_px", 25.0, False), (2, "height_px", 25.01, True),
    (0, "occluded", 0, True), (0, "occluded", 1, False),
    (1, "occluded", 1, True), (1, "occluded", 2, False),
    (2, "occluded", 2, True), (2, "occluded", 3, False),
    (0, "truncated", 0.15, True), (0, "truncated", 0.16, False),
    (1, "truncated", 0.30, True), (1, "truncated", 0.31, False),
    (2, "truncated", 0.50, True), (2, "truncated", 0.51, False),
]


@pytest.mark.parametrize("level, prop, value, counted", LEVEL_CASES,
                         ids=[f"L{c[0]}-{c[1]}={c[2]}" for c in LEVEL_CASES])
def test_difficulty_thresholds_decide_which_ground_truth_counts(level, prop, value, counted):
    gt = many_cars(50) + [[car(-8.0, 40.0, **{prop: value})]]
    dt = [[car(2.0, 20.0, score=0.9 - 0.001 * i)] for i in range(50)] + [[]]
    result = evaluate(frames(*gt), frames(*dt))
    # 51 ground truths, 50 found at precision 1: the 41 sampled recalls stop one short of recall 1.
    assert ap(result, "3d", "AP40", level) == pytest.approx(39 / 40 * 100 if counted else 100.0)
    assert ap(result, "3d", "AP11", level) == pytest.approx(10 / 11 * 100 if counted else 100.0)


@pytest.mark.parametrize("level, height, ignored", [(0, 39.99, True), (0, 40.0, False), (1, 24.99, True),
                                                    (1, 25.0, False), (2, 24.99, True), (2, 25.0, False)])
def test_detections_below_the_level_height_are_ignored(level, height, ignored):
    """A detection matching nothing, scored above every true positive: a false positive at the top of the
    ranking (AP40 below 100) unless it is lower than the level's minimum height (``<``, not ``<=``)."""
    gt = many_cars(50)
    dt = [[car(2.0, 20.0, score=0.5 - 0.001 * i)] for i in range(50)]
    dt[0].append(car(-8.0, 40.0, score=0.99, height_px=height))
    result = evaluate(frames(*gt), frames(*dt))
    assert (ap(result, "bev", "AP40", level) == pytest.approx(100.0)) is ignored


def sampled_recalls(found: int, total: int) -> int:
    """How many of the devkit's 41 score thresholds ``found`` true positives (best first, no false positive)
    give among ``total`` ground truths: its getThresholds walk, by hand."""
    current, kept = 0.0, 0
    for i in range(found):
        left, right = (i + 1) / total, (i + 2) / total if i < found - 1 else (i + 1) / total
        if (right - current) < (current - left) and i < found - 1:
            continue
        kept += 1
        current += 1 / 40
    return min(kept, 41)


def test_moderate_is_not_easy_nor_hard():
    """One set whose AP differs at each level, so a rule moved from one level to another changes a figure:
    two cars of 30 px (Moderate and Hard only) and one of occlusion 2 (Hard only), all missed, beside 50 found
    cars. Precision is 1 at every kept threshold, so AP40 is (kept - 1) / 40."""
    gt = many_cars(50) + [[car(-8.0, 40.0, height_px=30.0)], [car(-8.0, 40.0, height_px=30.0)],
                          [car(-8.0, 40.0, occluded=2)]]
    dt = [[car(2.0, 20.0, score=0.9 - 0.001 * i)] for i in range(50)] + [[], [], []]
    result = evaluate(frames(*gt), frames(*dt))
    for level, total in enumerate((50, 52, 53)):
        assert ap(result, "3d", "AP40", level) == pytest.approx((sampled_recalls(50, total) - 1) / 40 * 100)
    assert [ap(result, "3d", "AP40", level) for level in range(3)] == pytest.approx([100.0, 97.5, 95.0])


@pytest.mark.parametrize("level, prop, value, counted", LEVEL_CASES,
                         ids=[f"L{c[0]}-{c[1]}={c[2]}" for c in LEVEL_CASES])
def test_an_objects_difficulty_is_where_the_evaluation_counts_it(level, prop, value, counted):
    """``kitti.difficulty`` (which labels training selects by) and the evaluation draw the same lines."""
    from tadp.core.kitti import difficulty

    obj = car(-8.0, 40.0, **{prop: value})
    assert (0 <= difficulty(obj) <= level) is counted
