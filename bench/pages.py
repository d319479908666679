"""The docs pages that commands write, never hands: ``docs/performance.md`` (``make bench``) and
``docs/model-card.md`` (``make card``). Each opens with a stamp line naming the command, the commit and the
machine; :func:`read_stamp` reads it back, and ``tests/test_pages.py`` holds the committed pages to the stamp
and to the sections their generator writes, so a page and its generator cannot drift apart."""

from __future__ import annotations

import datetime
import json
import re
import statistics
import subprocess
from pathlib import Path

import numpy as np

__all__ = ["page_stamp", "stamp_line", "read_stamp", "headings", "performance_page", "model_card",
           "PERFORMANCE_COMMAND", "CARD_COMMAND", "POINT_BANDS"]

PERFORMANCE_COMMAND = "make bench"
CARD_COMMAND = "make card"
_STAMP = re.compile(r"^Written by `(?P<command>[^`]+)` at commit `(?P<commit>[0-9a-f]{7,40})(?P<dirty>\+changes)?` "
                    r"on (?P<machine>.+), (?P<date>\d{4}-\d{2}-\d{2} \d{2}:\d{2} UTC)\. Do not edit: run the command "
                    r"again\.$", re.MULTILINE)
# Points-in-box bands of the real-frame recall (the bands), high to low.
POINT_BANDS = ((">= 200", 200, None), ("50-200", 50, 200), ("10-50", 10, 50), ("< 10", 0, 10))


def page_stamp(command: str, machine: dict | None = None) -> dict:
    """``{"command", "commit", "dirty", "machine", "date"}`` for a page written now from this checkout."""
    from tadp.bench.run import machine_description

    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    machine = machine or machine_description()
    isa = ", ".join(machine.get("isa", [])) or "none of AVX2, FMA, AVX-512, AMX"
    # The pages themselves are what the command rewrites; other uncommitted changes mark the stamp.
    changed = [line for line in git("status", "--porcelain", "--untracked-files=no").splitlines()
               if not line.endswith(("docs/performance.md", "docs/model-card.md"))]
    return {"command": command, "commit": git("rev-parse", "--short=12", "HEAD").strip() or "0000000",
            "dirty": bool(changed), "machine": f"{machine['cpu']} ({machine['cores']} cores; {isa})",
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def stamp_line(stamp: dict) -> str:
    return (f"Written by `{stamp['command']}` at commit `{stamp['commit']}{'+changes' if stamp['dirty'] else ''}` "
            f"on {stamp['machine']}, {stamp['date']}. Do not edit: run the command again.")


def read_stamp(text: str) -> dict | None:
    """The stamp of a written page, or None where it has none."""
    match = _STAMP.search(text)
    if match is None:
        return None
    fields = match.groupdict()
    fields["dirty"] = bool(fields["dirty"])
    return fields


def headings(text: str) -> list[str]:
    """The page's ``#``-headings in order, with the figures taken out of them (what a generator always writes)."""
    return [re.sub(r"`[^`]*`", "`*`", line.strip()) for line in text.splitlines() if line.startswith("#")]


def performance_page(reports: list[dict], stamp: dict) -> str:
    """``docs/performance.md`` from ``tadp bench``'s reports (one per preset)."""
    from tadp.bench.peak import PEAK_SIZES
    from tadp.bench.report import peak_sources, to_markdown

    first = reports[0]
    lines = ["# Performance", "", stamp_line(stamp), "",
             "What each figure is: medians of repeated runs on the real KITTI frames and on the largest frame cut "
             "to growing radii; onnxruntime against PyTorch eager and spconv, per stage; the executed GFLOP per "
             "stage against the fp32 and int8 GEMM peaks measured on this machine in the same run; each file x runtime x "
             "precision end to end, and its boxes before NMS against the float32 file's; the presets, then OpenPCDet's "
             "own configs where they are beside the checkout (a user's model: `tadp bench --openpcdet-config "
             f"CFG=CKPT`). On another CPU the figures differ: run `{PERFORMANCE_COMMAND}` there.", "",
             "## Machine", "",
             f"- CPU: {first['machine']['cpu']}, {first['machine']['cores']} cores; instruction sets: "
             f"{', '.join(first['machine'].get('isa', [])) or 'none of those listed'}",
             f"- fp32 GEMM peak: {first['gemm_peak_gflops']:.0f} GFLOP/s"
             + peak_sources(first.get("gemm_peak_by_library_gflops"))
             + (f"; int8 GEMM peak (u8 x s8, 7-bit weights): {first['int8_gemm_peak_gops']:.0f} GOP/s"
                + peak_sources(first.get("int8_gemm_peak_by_library_gops")) if "int8_gemm_peak_gops" in first else "")
             + f"; each library's fastest run of square products {', '.join(map(str, PEAK_SIZES))} on a side",
             f"- threads: {first['threads']}; medians of {first['repeat']} runs", ""]
    for report in reports:
        title = (f"OpenPCDet `{Path(report['openpcdet_config']).name}`" if "openpcdet_config" in report
                 else f"`{report['preset']}`")
        lines += [f"## {title}", "", to_markdown(report), ""]
    return "\n".join(lines)


def _ap_rows(evaluation: dict, cls: str = "Car") -> list[str]:
    strict, loose = evaluation[cls]["strict"], evaluation[cls]["loose"]
    cell = lambda values: " / ".join("n/a" if np.isnan(v) else f"{v:.1f}" for v in values)  # noqa: E731
    return ["| metric | Easy / Moderate / Hard |", "|---|---|",
            f"| 3D AP40 @0.7 | {cell(strict['3d']['AP40'])} |",
            f"| BEV AP40 @0.7 | {cell(strict['bev']['AP40'])} |",
            f"| 2D bbox AP40 @0.7 | {cell(strict['bbox']['AP40'])} |",
            f"| 3D AP40 @0.5 | {cell(loose['3d']['AP40'])} |",
            f"| 3D AP11 @0.7 | {cell(strict['3d']['AP11'])} |"]


def _points_in_box(points: np.ndarray, box: np.ndarray) -> int:
    """Points of ``points [N, >= 3]`` inside the LiDAR box ``(x, y, z, l, w, h, yaw)``."""
    from tadp.models.training.sensor_augment import points_in_boxes

    return int(np.count_nonzero(points_in_boxes(points, np.asarray(box, dtype=np.float64)[None])))


def real_frame_cars(evaluation: dict, kitti_dir: Path) -> list[dict]:
    """Each labelled car of the evaluated real frames: frame, range, points in its box, KITTI difficulty, found,
    score (from ``tadp eval``'s ``recall_summary`` and ``frames``)."""
    from tadp.core.kitti import Calibration, camera_to_lidar_boxes, difficulty, read_labels, read_points

    cars = []
    for car in evaluation["recall_summary"]["cars"]:
        frame = evaluation["frames"][car["frame"]]
        obj = read_labels(kitti_dir / "label_2" / f"{frame}.txt")[car["index"]]
        box = camera_to_lidar_boxes(obj.camera_box, Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt"))[0]
        cars.append({"frame": frame, "range_m": float(np.hypot(box[0], box[1])),
                     "points": _points_in_box(read_points(kitti_dir / "velodyne" / f"{frame}.bin"), box),
                     "difficulty": difficulty(obj), "truncated": obj.truncated, "found": car["found"],
                     "score": car["score"]})
    return cars


def _recall_rows(cars: list[dict]) -> list[str]:
    rows = ["| cars | found at BEV IoU 0.5 |", "|---|---|"]
    for level, name in enumerate(("Easy", "Moderate", "Hard")):
        group = [c for c in cars if c["difficulty"] == level]
        rows.append(f"| KITTI {name} | {sum(c['found'] for c in group)} of {len(group)} |")
    group = [c for c in cars if c["difficulty"] < 0]
    rows.append(f"| not rated by KITTI | {sum(c['found'] for c in group)} of {len(group)} |")
    for name, low, high in POINT_BANDS:
        group = [c for c in cars if c["points"] >= low and (high is None or c["points"] < high)]
        rows.append(f"| {name} points in the box | {sum(c['found'] for c in group)} of {len(group)} |")
    return rows


def model_card(runs: Path, kitti_dir: Path, onnx_path: Path, checkpoint: Path | None, stamp: dict) -> str:
    """``docs/model-card.md`` from ``make card``'s outputs in ``runs`` (``val-eval.json``, ``kitti-eval.json``,
    ``accuracy.json``), the real frames, the exported file and the checkpoint's training record."""
    from tadp.bench.accuracy import to_markdown as accuracy_markdown
    from tadp.runtime.metadata import ModelMetadata
    from tadp.runtime.openvino_backend import read_metadata_props

    val = json.loads((runs / "val-eval.json").read_text())
    real = json.loads((runs / "kitti-eval.json").read_text())
    accuracy = json.loads((runs / "accuracy.json").read_text())
    metadata = ModelMetadata.from_props(read_metadata_props(onnx_path))
    threshold = metadata.operating_threshold or {}
    cars = real_frame_cars(real, kitti_dir)
    summary = real["recall_summary"]
    frames = len(real["frames"])
    found_scores = [c["score"] for c in cars if c["found"]]
    record = {}
    if checkpoint is not None and checkpoint.with_suffix(".training.json").is_file():
        record = json.loads(checkpoint.with_suffix(".training.json").read_text())
    val_recall = val["recall_summary"]
    real_data = _real_data(record)
    trained_on = (f"Trained on synthetic scenes, then fine-tuned with the real labelled frames of `{real_data}` "
                  "(as backgrounds, and as an object bank pasted into every frame)" if real_data
                  else "Trained on synthetic scenes only")
    lines = [f"# Model card: `{metadata.preset}`", "", stamp_line(stamp), "",
             "## Summary", "",
             f"{trained_on}. On the {frames} real KITTI test frames it finds "
             f"{summary['found']} of {summary['total']} labelled cars at BEV IoU >= 0.5, with "
             f"{summary['false_positives'] / max(frames, 1):.1f} false positives per frame; the cars it finds score "
             f"{statistics.median(found_scores) if found_scores else float('nan'):.2f} at the median"
             + (" (calibrated scores: a score reads as the share of detections at that score that are cars)"
                if metadata.score_calibration else "") + ". On its "
             f"held-out synthetic split, 3D AP40 @0.7 moderate is {val['Car']['strict']['3d']['AP40'][1]:.1f}. "
             "`make export` and `make serve` use it by default.", "",
             "## The model", "",
             "| | |", "|---|---|",
             f"| preset | `{metadata.preset}` |",
             f"| file | `{onnx_path.name}`: NMS IoU {metadata.nms_iou:g}, classes "
             f"{', '.join(metadata.class_names)} |",
             f"| operating threshold | {threshold.get('value', metadata.score_threshold):g}"
             + (" (calibrated scale)" if metadata.score_calibration else "") + ", recorded in the file |"]
    if metadata.score_calibration:
        lines.append(f"| score map | `{metadata.score_calibration['formula']}`, slope "
                     f"{metadata.score_calibration['slope']:.3f}, offset {metadata.score_calibration['offset']:.3f}, "
                     "recorded in the file; applied by the runtime |")
    if record:
        lines.append(f"| training | {record.get('step', '?')} steps, {record.get('seconds', 0) / 3600:.1f} hours "
                     f"in this part, on `{record.get('data', '?')}` ({record.get('train_frames', '?')} synthetic "
                     "frames)" + (f" and the real frames of `{real_data}`" if real_data else "")
                     + (f", from weights {record['init_sha256'][:12]}" if record.get("init_sha256") else "")
                     + f"; the record beside the checkpoint (`{checkpoint.with_suffix('.training.json').name}`) "
                       "has every part's settings |")
    lines += ["", "## What each choice was made on", "", *_choices(threshold, metadata, real_data), "",
              *_calibration_section(threshold),
              "## Held-out synthetic split", "",
              f"`{accuracy['val_dir']}`: {len(val['frames'])} frames, {val_recall['total']} "
              f"labelled cars; {val_recall['found']} found at BEV IoU >= 0.5, {val_recall['false_positives']} false "
              "positives.", "", *_ap_rows(val), "",
              "## Real KITTI frames (the test set)", "",
              f"{frames} frames, {summary['total']} labelled cars: {summary['found']} found at BEV IoU >= 0.5, "
              f"{summary['false_positives']} false positives ({summary['false_positives'] / max(frames, 1):.2f} per "
              "frame).", "", *_ap_rows(real), "", *_recall_rows(cars), "",
              "| frame | range m | points in box | KITTI difficulty | truncated | found | score |",
              "|---|---|---|---|---|---|---|"]
    for c in sorted(cars, key=lambda c: (c["frame"], c["range_m"])):
        level = ("Easy", "Moderate", "Hard")[c["difficulty"]] if c["difficulty"] >= 0 else "-"
        score = "-" if c["score"] is None else f"{c['score']:.2f}"
        lines.append(f"| {c['frame']} | {c['range_m']:.1f} | {c['points']} | {level} | {c['truncated']:.2f} | "
                     f"{'yes' if c['found'] else 'no'} | {score} |")
    lines += ["", "## Runtimes and precisions", "", accuracy_markdown(accuracy), "",
              "## Reproduce", "",
              f"`{CARD_COMMAND}` exports the file if needed, generates the synthetic splits, runs `tadp detect` and "
              "`tadp eval` on the first and the real frames and `tadp accuracy` over every runtime x precision "
              "(every split), then writes this page "
              "(`tadp card`). `make train` continues the committed run from its optimizer state; `make adapt` "
              "trains the fold models and calibrates the file (`tadp calibrate`).", ""]
    return "\n".join(lines)


def _real_data(record: dict) -> str | None:
    """The real folder the last part of the training read (``tadp train --real``), if any."""
    parts = record.get("configs") or [record.get("config") or {}]
    folder = parts[-1].get("real_data") if parts else None
    return Path(folder).name if folder else None  # the folder's name: where it lies differs between machines


def _choices(threshold: dict, metadata, real_data: str | None) -> list[str]:
    lines = []
    if real_data:
        lines.append(f"- The weights: the last step of a recipe fixed before any result was read (no checkpoint "
                     f"was picked); the real frames of `{real_data}` were trained on, never the test frames.")
    else:
        lines.append("- The weights and the checkpoint were chosen on synthetic validation frames, never on the "
                     "real frames below.")
    if threshold.get("chosen_on"):
        what = "score map and operating threshold" if metadata.score_calibration else "operating threshold"
        lines.append(f"- The {what}: chosen on {threshold['chosen_on']} (`tadp calibrate`"
                     if threshold.get("cross_validation") else f"- The {what}: chosen on `{threshold['chosen_on']}` "
                     "(`tadp export --choose-threshold-on`")
        lines[-1] += "), never on the real frames below."
    lines.append("- The real frames (`../shared/data/kitti`) are the test set: read by this card and by the tests, "
                 "measured once per written card.")
    return lines


def _reliability_rows(rows: list[dict]) -> list[str]:
    return [f"| {r['low']:.2f}-{r['high']:.2f} | {r['detections']} | "
            + ("-" if r["precision"] is None else f"{r['precision']:.2f}") + " |" for r in rows]


def _calibration_section(threshold: dict) -> list[str]:
    """The cross-validation estimates and the reliability curves :mod:`tadp.export.calibration` records."""
    if not threshold.get("cross_validation"):
        return []
    lines = ["## Scores and threshold, cross-validated on real frames", "",
             "Each real frame is scored by a model trained without it; each fold's row is measured with the score "
             "map and threshold chosen without that fold.", "",
             "| held-out real frames | threshold | cars found | false positives | found cars' scores |",
             "|---|---|---|---|---|"]
    for e in threshold["cross_validation"]:
        scores = ", ".join(f"{v:.2f}" for v in e.get("found_scores", [])) or "-"
        lines.append(f"| {', '.join(e['held_out'])} | {e['threshold']:.3f} | {e['found']} of {e['total']} | "
                     f"{e['false_positives']} | {scores} |")
    curves = threshold.get("reliability", {})
    for key, title in (("synthetic", "synthetic split"), ("real_out_of_fold", "real frames, out of fold"),
                       ("synthetic_uncalibrated", "synthetic split, graph scores"),
                       ("real_out_of_fold_uncalibrated", "real frames, out of fold, graph scores")):
        if key in curves:
            lines += ["", f"Reliability, {title}: detections per score bin and the share that are cars.", "",
                      "| score | detections | precision |", "|---|---|---|", *_reliability_rows(curves[key])]
    return lines + [""]
