"""The docs pages that commands write (``docs/performance.md`` by ``make bench``, ``docs/model-card.md`` by
``make card``): the committed pages carry their generator's stamp and exactly the headings and table headers
it writes, so a page cannot be edited away from its generator, nor the generator changed without the page."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tadp.bench.pages import (CARD_COMMAND, PERFORMANCE_COMMAND, _points_in_box, headings, model_card,
                              performance_page, read_stamp, stamp_line)
from tadp.cli import main

ROOT = Path(__file__).resolve().parents[1]
STAMP = {"command": "make bench", "commit": "0123456789ab", "dirty": False,
         "machine": "AMD EPYC (2 cores; avx2, fma)", "date": "2026-12-22 12:00 UTC"}
STAGES = ("voxelize", "index maps", "sparse backbone", "neck", "head", "decode")


def _structure(text: str) -> list[str]:
    """Headings and table header rows, in order (the parts a generator always writes, figures aside)."""
    lines = text.splitlines()
    tables = [lines[k] for k in range(len(lines) - 1) if lines[k].startswith("|") and lines[k + 1].startswith("|---")]
    return headings(text) + [t.split("|")[1].strip() + " ..." for t in tables]


def _committed(name: str) -> str:
    page = ROOT / "docs" / name
    assert page.is_file(), f"docs/{name} is missing: run `{PERFORMANCE_COMMAND if 'perf' in name else CARD_COMMAND}`"
    return page.read_text()


def _check_stamp(text: str, command: str) -> None:
    stamp = read_stamp(text)
    assert stamp is not None, f"no stamp line; the page was not written by `{command}`"
    assert stamp["command"] == command
    if (ROOT / ".git").exists():  # the stamped commit is in this history
        known = subprocess.run(["git", "cat-file", "-e", f"{stamp['commit']}^{{commit}}"], cwd=ROOT)
        assert known.returncode == 0, f"stamped commit {stamp['commit']} is not in this repository's history"


def test_stamp_round_trip():
    assert read_stamp("# Page\n\n" + stamp_line(STAMP) + "\n") == STAMP
    assert read_stamp(stamp_line(dict(STAMP, dirty=True)))["dirty"] is True
    assert read_stamp("Written by hand.") is None


def _report(preset: str, service: bool = True, boxes: int = 0) -> dict:
    """A benchmark report with every section :func:`tadp.bench.report.to_markdown` writes (the service's only
    where it was measured: ``tadp bench`` serves the first preset's file alone; boxes before NMS to compare only
    for a trained model, ``boxes`` of them)."""
    stage = dict.fromkeys(STAGES, 1.0)
    cloud = {"points": 100, "voxels": 50, "onnx_ms": 10.0, "eager_ms": 20.0, "speedup_onnx_vs_eager": 2.0,
             "nms_ms": 0.5, "spconv_backbone_ms": 5.0, "ours_torch_backbone_1thread_ms": 6.0,
             "onnx_stage_ms": stage, "onnx_stage_alone_ms": stage, "eager_stage_ms": stage,
             "gflop": dict.fromkeys(STAGES, 0.1), "sparse_gemm_onnx_ms": 0.5, "sparse_real_pair_gflop": 0.05}
    clients = {str(c): {"p50_ms": 10.0, "p95_ms": 11.0, "p99_ms": 12.0, "requests_per_s": 5.0} for c in (1, 2, 4)}
    report = {"preset": preset, "threads": 2, "repeat": 3, "command": "tadp bench", "gemm_peak_gflops": 100.0,
              "machine": {"cpu": "AMD EPYC", "cores": 2, "isa": ["avx2"]}, "clouds": {"KITTI 000008": cloud},
              "runtimes": {"f32 onnxruntime f32": {"KITTI 000008": 10.0}},
              "openvino_stages": {"f32": {"stage_ms": {"KITTI 000008": stage}}},
              "openvino_int8_stages": {"stage_ms": {"KITTI 000008": stage}}, "int8_gemm_peak_gops": 400.0,
              "pre_nms_agreement": {"int8 onnxruntime f32": {
                  "matched": boxes, "total": boxes, "worst_score_difference": 0.01 if boxes else None,
                  "mean_score_difference": 0.005 if boxes else None}}}
    if service:
        report["service"] = dict(clients, peak_rss_mb=300.0, mixed_rss_mb=[290.0], mixed_requests_per_round=8)
    return report


def test_performance_page_is_the_generators_output():
    text = _committed("performance.md")
    _check_stamp(text, PERFORMANCE_COMMAND)
    presets = [h for h in headings(text) if h.startswith("## `")]
    openpcdet = [h for h in headings(text) if h.startswith("## OpenPCDet `")]
    assert presets, "the page names no preset"
    # The first preset is the shipped, trained one: its boxes before NMS are compared; the others are untrained.
    reports = [_report(f"p{k}", service=k == 0, boxes=10 if k == 0 else 0) for k in range(len(presets))]
    reports += [dict(_report(f"c{k}", service=False), openpcdet_config=f"cfgs/c{k}.yaml") for k in range(len(openpcdet))]
    expected = performance_page(reports, STAMP)
    assert _structure(text) == _structure(expected)


def test_points_in_box_by_hand():
    points = np.array([[0, 0, 0], [1.9, 0.9, 0.9], [2.1, 0, 0], [0, 1.1, 0], [0, 0, 1.1], [0.9, 1.9, 0]], float)
    assert _points_in_box(points, np.array([0, 0, 0, 4, 2, 2, 0.0])) == 2  # l along x: the first two
    # Turned a quarter: l along y, so the first, the fourth and the last, not the second.
    assert _points_in_box(points, np.array([0, 0, 0, 4, 2, 2, np.pi / 2])) == 3
    assert _points_in_box(points + [10, 0, 0], np.array([10, 0, 0, 4, 2, 2, 0.0])) == 2  # about its own centre


@pytest.fixture(scope="module")
def card_runs(kitti_dir, tmp_path_factory):
    """``make card``'s three JSON files, made quickly: ``tadp eval`` of the labels against themselves (with a
    score) stands in for both splits, and an accuracy report of one row."""
    runs = tmp_path_factory.mktemp("card")
    predictions = runs / "pred"
    predictions.mkdir()
    for label in (kitti_dir / "label_2").glob("*.txt"):
        lines = [f"{line.strip()} 0.9" for line in label.read_text().splitlines() if line.strip()]
        (predictions / label.name).write_text("\n".join(lines) + "\n")
    for name in ("val-eval.json", "kitti-eval.json"):
        main(["eval", "--gt", str(kitti_dir), "--pred", str(predictions), "--json", str(runs / name)])
    real = {"found": 1, "total": 1, "false_positives": 0, "min_iou": 0.5}
    held_out = [{"dir": f"runs/synth/{name}", "frames": 7, "3d_AP40_moderate": 90.0} for name in ("val", "held-out")]
    row = {"file": "f32", "runtime": "onnxruntime", "precision": "f32", "name": "f32 onnxruntime f32",
           "ms_median": 100.0, "val": {"3d_AP40_moderate": 90.0}, "real": real, "val_matched": [1, 1],
           "real_matched": [1, 1], "ap40_3d_delta": 0.0, "held_out": held_out,
           "pooled": {"frames": 14, "3d_AP40_moderate": 90.0}}
    # A second combination, with how far it moves the reference's boxes.
    rms = dict.fromkeys(("x", "y", "z", "l", "w", "h", "yaw", "score"), 0.01)
    int8 = dict(row, file="int8", name="int8 onnxruntime f32", box_noise={"pairs": 1, "rms": rms, "mean_iou_3d": 0.97},
                jittered_reference_ap40=[89.0, 90.0],
                jittered_reference_ap40_scaled={"0.1": [90.0, 90.0], "0.25": [89.5, 90.0], "0.5": [89.0, 90.0]})
    (runs / "accuracy.json").write_text(json.dumps({"val_dir": "runs/synth/val", "val_frames": 7,
                                                    "kitti_dir": str(kitti_dir), "threads": 1, "openvino": False,
                                                    "rows": [row, int8], "not_run": {}}))
    return runs


def test_model_card_is_the_generators_output(card_runs, kitti_dir, shipped_onnx):
    text = _committed("model-card.md")
    _check_stamp(text, CARD_COMMAND)
    checkpoint = ROOT / "checkpoints" / "tadp_lite_kitti_car.safetensors"
    expected = model_card(card_runs, kitti_dir, shipped_onnx[0], checkpoint if checkpoint.exists() else None,
                          dict(STAMP, command=CARD_COMMAND))
    assert _structure(text) == _structure(expected)
    # With the labels as predictions every labelled car is found, at the labels' score.
    rows = [line for line in expected.splitlines() if line.startswith("| 0000")]
    assert rows and all(line.split("|")[6].strip() == "yes" and line.split("|")[7].strip() == "0.90"
                        for line in rows)


def test_card_command_refuses_without_make_cards_outputs(tmp_path):
    with pytest.raises(SystemExit, match="lacks val-eval.json, kitti-eval.json, accuracy.json"):
        main(["card", "--runs", str(tmp_path), "--out", str(tmp_path / "card.md")])
    assert not (tmp_path / "card.md").exists()
