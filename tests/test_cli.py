"""The ``tadp`` command as a user scripts it: both backends of ``tadp detect`` run the same weights by default
and give the same boxes; KITTI labels and pictures are written; ``tadp detect`` on the onnx backend never
imports torch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from support import load_frame

SHIPPED_WEIGHTS = "trained checkpoint tadp_lite_kitti_car.safetensors"


def tadp(*args: str, cwd=None) -> dict:
    out = subprocess.run([sys.executable, "-m", "tadp.cli", *args], capture_output=True, text=True, timeout=600,
                         cwd=cwd)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_detect_backends_agree_and_say_which_weights_ran(shipped_onnx, kitti_dir, tmp_path):
    path, checkpoint = shipped_onnx
    frame = str(kitti_dir / "velodyne" / "000008.bin")
    tadp("detect", frame, "--onnx", str(path), "--json", str(tmp_path / "onnx.json"), "--threads", "1",
         "--kitti-labels", str(tmp_path / "labels"), "--calib", str(kitti_dir / "calib"), "--png", str(tmp_path))
    tadp("detect", frame, "--backend", "torch", "--json", str(tmp_path / "torch.json"), "--threads", "1")
    onnx_run, torch_run = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("onnx", "torch"))
    assert (onnx_run["backend"], torch_run["backend"]) == ("onnxruntime", "torch")
    if checkpoint is not None:  # the torch backend picks the shipped checkpoint by default, as tadp export does
        assert onnx_run["weights"] == torch_run["weights"] == SHIPPED_WEIGHTS
    a, b = onnx_run["results"][0], torch_run["results"][0]
    assert a["num_points"] == b["num_points"] == len(load_frame(kitti_dir, "000008"))
    assert [x["label"] for x in a["boxes"]] == [x["label"] for x in b["boxes"]]
    for x, y in zip(a["boxes"], b["boxes"]):
        assert x["score"] == pytest.approx(y["score"], abs=1e-4) and x["x"] == pytest.approx(y["x"], abs=1e-3)
    labels = (tmp_path / "labels" / "000008.txt").read_text().splitlines()
    assert len(labels) <= len(a["boxes"]) and all(len(line.split()) == 16 for line in labels)
    assert (tmp_path / "000008.png").stat().st_size > 1000


def test_detect_with_the_onnx_backend_never_imports_torch(shipped_onnx, kitti_dir):
    code = ("import sys\nfrom tadp.cli import main\n"
            f"main(['detect', {str(kitti_dir / 'velodyne' / '000008.bin')!r}, '--onnx', {str(shipped_onnx[0])!r}, "
            "'--threads', '1'])\nassert 'torch' not in sys.modules, 'tadp detect imported torch'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout)["results"][0]["num_points"] == 17238


@pytest.mark.parametrize("argv", [
    ["train", "--data", "nowhere", "--object-dropout", "1.5"],
    ["train", "--data", "nowhere", "--object-dropout", "-0.1"],
    ["average-weights", "--first", "a.safetensors", "--second", "b.safetensors", "--weight", "2", "--out", "c"],
])
def test_shares_outside_zero_to_one_are_refused_before_anything_runs(argv, capsys):
    from tadp.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and "must lie in [0, 1]" in capsys.readouterr().err


def test_commands_are_registered_by_their_groups_with_the_runtimes_choices():
    """One module per command group (tadp/cli/), each registering its commands; the runtime and precision choices
    are the runtime's own."""
    import argparse

    from tadp import cli
    from tadp.cli import common
    from tadp.runtime.detector import PRECISIONS, RUNTIMES

    assert (common.RUNTIMES, common.PRECISIONS) == (RUNTIMES, PRECISIONS)
    groups = {}
    for group in cli.GROUPS:
        commands = argparse.ArgumentParser().add_subparsers()
        group.register(commands)
        groups[group.__name__.rsplit(".", 1)[1]] = sorted(commands.choices)
    assert groups == {"model": ["accuracy", "calibrate", "card", "export", "info", "parity"], "detect": ["detect", "detect-batch", "eval"],
                      "serve": ["serve"], "train": ["average-weights", "bench-train", "scan-stats", "synth", "train"],
                      "bench": ["bench", "bench-ops", "bench-serve"]}
    parser = cli.build_parser()
    for argv in (["serve"], ["detect", "a.bin"], ["detect-batch", "d", "--out", "o"], ["parity"]):
        args = parser.parse_args(argv)
        assert args.runtime in (None, "onnxruntime") and args.precision in (None, "f32")
    assert parser.parse_args(["info"]).preset == parser.parse_args(["export"]).preset == common.DEFAULT_PRESET
    # The int8 choices are the quantizer's own, spelled in the parser so that it needs no onnx import.
    from tadp.cli.model import INT8_CALIBRATION_METHODS
    from tadp.export.quantize import CALIBRATION_METHODS, DEFAULT_METHOD, SCOPES

    export = parser.parse_args(["export"])
    assert INT8_CALIBRATION_METHODS == CALIBRATION_METHODS and export.calibration_method == DEFAULT_METHOD
    assert export.int8_scope == "all" and export.int8_scope in SCOPES


def test_one_box_schema_in_python_cli_batch_and_http(shipped_onnx, kitti_dir, tmp_path):
    """The HTTP response's box is the reference: the Python Box, ``tadp detect``'s JSON and ``tadp detect-batch``'s
    write the same fields with the same values on a real frame, each document naming the schema's version
    (the Ray service runs the same app: tests/test_ray.py compares its answers with it)."""
    from fastapi.testclient import TestClient

    from tadp.cli import main
    from tadp.core.cloud_formats import read_cloud
    from tadp.core.pipeline import BOX_SCHEMA
    from tadp.runtime.batch import BatchOptions, detect_batch
    from tadp.runtime.detector import Detector
    from tadp.service.app import create_app
    from tadp.service.schemas import BoxOut
    from tadp.service.settings import Settings

    path = str(shipped_onnx[0])
    frame = kitti_dir / "velodyne" / "000008.bin"
    python = [b.as_dict() for b in Detector(path, threads=1).detect(read_cloud(frame)).boxes]
    assert python and list(python[0]) == list(BoxOut.model_fields)
    main(["detect", str(frame), "--onnx", path, "--threads", "1", "--json", str(tmp_path / "detect.json")])
    cli = json.loads((tmp_path / "detect.json").read_text())
    (tmp_path / "clouds").mkdir()
    (tmp_path / "clouds" / frame.name).write_bytes(frame.read_bytes())
    detect_batch(tmp_path / "clouds", tmp_path / "batch", BatchOptions(path, threads=1))
    batch = json.loads((tmp_path / "batch" / "json" / "000008.json").read_text())
    with TestClient(create_app(Settings(model_path=path, threads=1))) as client:
        http = client.post("/detect", content=frame.read_bytes(),
                           headers={"Content-Type": "application/octet-stream"}).json()
    assert cli["box_schema"] == batch["box_schema"] == http["box_schema"] == BOX_SCHEMA
    assert python == cli["results"][0]["boxes"] == batch["boxes"] == http["boxes"]
    assert {b["label"] for b in python} == {"Car"}


def test_one_precision_spelling_and_the_old_one_still_read(capsys):
    from tadp.cli import build_parser

    for command in (["export"], ["train", "--data", "d"]):
        args = build_parser().parse_args([*command, "--precision", "fp32"])
        assert args.precision == "f32" and "precision 'fp32' is now spelled 'f32'" in capsys.readouterr().err
        assert build_parser().parse_args([*command, "--precision", "f32"]).precision == "f32"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "--precision", "bf16"])  # a runtime's precision, not a file's
    assert "choose from f32, int8" in capsys.readouterr().err


def test_bench_refuses_an_openpcdet_model_it_cannot_time_before_timing_anything(kitti_dir, tmp_path):
    """A missing config, a model of 5 point columns (the frames have 4) and a missing checkpoint: each refused by
    name before the presets' benchmark starts (no report written)."""
    from pathlib import Path

    from tadp.cli import main

    cfgs = Path(__file__).resolve().parents[2] / "shared" / "reference" / "openpcdet" / "cfgs"
    out = tmp_path / "bench.json"
    cases = [(str(tmp_path / "nope.yaml"), "cannot read")]
    if cfgs.is_dir():
        cases += [(str(cfgs / "nuscenes_models" / "cbgs_voxel0075_res3d_centerpoint.yaml"), "reads 5 point columns"),
                  (f"{cfgs / 'kitti_models' / 'pointpillar.yaml'}={tmp_path / 'pp.pth'}", "no checkpoint file")]
    for spec, why in cases:
        with pytest.raises(SystemExit, match=why):
            main(["bench", "--quick", "--openpcdet-config", spec, "--json", str(out)])
    assert not out.exists()


def test_export_refuses_calibration_frames_it_cannot_read_before_exporting(tmp_path):
    from tadp.cli import main

    with pytest.raises(SystemExit, match="no velodyne/\\*.bin frames there"):
        main(["export", "--precision", "int8", "--calibration-real", str(tmp_path), "--out", str(tmp_path / "a.onnx")])
    with pytest.raises(SystemExit, match="add --precision int8"):
        main(["export", "--calibration-real", str(tmp_path), "--out", str(tmp_path / "a.onnx")])
    assert not (tmp_path / "a.onnx").exists()


def test_accuracy_refuses_a_split_it_cannot_measure_before_detecting(tmp_path):
    """A folder without frames, one without labels, and a split given twice (pooled, its frames would count
    twice): each refused by name, no report written."""
    from tadp.cli import main
    from tadp.models.training.synth import write_dataset

    split = write_dataset(tmp_path / "split", 1, seed=900_000, progress=False)
    unlabelled = tmp_path / "unlabelled"
    (unlabelled / "velodyne").mkdir(parents=True)
    (unlabelled / "velodyne" / "000000.bin").write_bytes((split / "velodyne" / "000000.bin").read_bytes())
    out = tmp_path / "accuracy.json"
    for vals, why in (([tmp_path / "empty"], "has no frames"), ([split, unlabelled], "has no labels"),
                      ([split, tmp_path / "split" / ".." / "split"], "is given twice")):
        argv = ["accuracy", "--json", str(out)] + [a for v in vals for a in ("--val", str(v))]
        with pytest.raises(SystemExit, match=why):
            main(argv)
    assert not out.exists()
