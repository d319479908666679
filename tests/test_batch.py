"""``tadp detect-batch`` / ``runtime.batch``: a folder of real KITTI sweeps (linked, not copied) plus bad files,
detected over a process pool, against the in-process Detector on the same files; resuming and failures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tadp.core.kitti import Calibration, read_points
from tadp.runtime.batch import BatchOptions, LocalRunner, cloud_files, detect_batch
from tadp.runtime.detector import Detector

FRAMES = ("000002", "000008")


@pytest.fixture()
def cloud_dir(kitti_dir, tmp_path):
    """Two real sweeps (symlinks), one of them again as .npy, a truncated .bin and a file of another kind."""
    folder = tmp_path / "clouds"
    folder.mkdir()
    for frame in FRAMES:
        (folder / f"{frame}.bin").symlink_to(kitti_dir / "velodyne" / f"{frame}.bin")
    np.save(folder / "cropped.npy", read_points(kitti_dir / "velodyne" / "000008.bin")[::3])
    (folder / "truncated.bin").write_bytes(b"\x00" * 13)  # not a whole number of 16-byte points
    (folder / "notes.txt").write_text("not a cloud")
    return folder


def _json(out: Path, stem: str) -> dict:
    return json.loads((out / "json" / f"{stem}.json").read_text())


def test_pool_matches_the_in_process_detector_and_records_the_bad_file(shipped_onnx, cloud_dir, tmp_path):
    out = tmp_path / "out"
    summary = detect_batch(cloud_dir, out, BatchOptions(str(shipped_onnx[0]), threads=1), LocalRunner(2))
    assert [p.name for p in cloud_files(cloud_dir)] == ["000002.bin", "000008.bin", "cropped.npy", "truncated.bin"]
    assert (summary.files, summary.done, summary.skipped, summary.failed) == (4, 3, 0, 1)
    assert summary.frames_per_second > 0
    errors = [json.loads(line) for line in (out / "errors.jsonl").read_text().splitlines()]
    assert [(Path(e["file"]).name, e["error"]) for e in errors] == [("truncated.bin", "CloudFormatError")]
    assert "16" in errors[0]["message"] or "multiple" in errors[0]["message"]
    assert not (out / "json" / "truncated.json").exists()
    assert json.loads((out / "summary.json").read_text())["done"] == 3

    detector = Detector(shipped_onnx[0], threads=1)
    for stem, points in (("000002", read_points(cloud_dir / "000002.bin")),
                         ("000008", read_points(cloud_dir / "000008.bin")),
                         ("cropped", np.load(cloud_dir / "cropped.npy"))):
        expected = [b.as_dict() for b in detector.detect(points).boxes]
        record = _json(out, stem)
        assert record["num_points"] == len(points)
        assert record["boxes"] == expected  # one thread each: the same arithmetic, and JSON keeps every float
    assert any(_json(out, f)["boxes"] for f in FRAMES), "the shipped model finds nothing on either real sweep"


def test_rerun_skips_what_is_done_and_redoes_what_is_missing(shipped_onnx, cloud_dir, tmp_path):
    out = tmp_path / "out"
    options = BatchOptions(str(shipped_onnx[0]), threads=1)
    detect_batch(cloud_dir, out, options)
    first = _json(out, "000008")
    (out / "json" / "000002.json").unlink()
    again = detect_batch(cloud_dir, out, options)
    assert (again.done, again.skipped, again.failed) == (1, 2, 1)  # 000002 redone, the truncated file retried
    assert _json(out, "000008") == first
    assert detect_batch(cloud_dir, out, options, overwrite=True).done == 3
    assert not list(out.rglob("*.partial"))


def test_kitti_labels_with_the_calibration_beside_the_clouds(shipped_onnx, kitti_dir, tmp_path):
    """KITTI's own layout: velodyne/ beside calib/; the CLI finds the calibration and writes label_2/."""
    root = tmp_path / "kitti"
    (root / "velodyne").mkdir(parents=True)
    (root / "calib").mkdir()
    for frame in FRAMES:
        (root / "velodyne" / f"{frame}.bin").symlink_to(kitti_dir / "velodyne" / f"{frame}.bin")
        (root / "calib" / f"{frame}.txt").symlink_to(kitti_dir / "calib" / f"{frame}.txt")
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "tadp.cli", "detect-batch", str(root / "velodyne"), "--out", str(out),
                          "--onnx", str(shipped_onnx[0]), "--workers", "1", "--threads", "1"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert (report["done"], report["failed"], report["labels"]) == (2, 0, True)
    detector = Detector(shipped_onnx[0], threads=1)
    for frame in FRAMES:
        result = detector.detect(read_points(kitti_dir / "velodyne" / f"{frame}.bin"))
        calib = Calibration.from_file(kitti_dir / "calib" / f"{frame}.txt")
        assert (out / "label_2" / f"{frame}.txt").read_text() == result.kitti_labels(calib)


def test_cli_exit_code_and_missing_calibration(shipped_onnx, cloud_dir, tmp_path):
    calib = tmp_path / "calib"
    calib.mkdir()
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "tadp.cli", "detect-batch", str(cloud_dir), "--out", str(out),
                          "--onnx", str(shipped_onnx[0]), "--calib", str(calib), "--threads", "1"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stderr  # every cloud failed: no calibration file for any of them
    report = json.loads(run.stdout)
    assert (report["done"], report["failed"]) == (0, 4)
    assert {e["error"] for e in report["errors"]} == {"FileNotFoundError", "CloudFormatError"}
    missing = subprocess.run([sys.executable, "-m", "tadp.cli", "detect-batch", str(tmp_path / "nowhere"), "--out",
                              str(out), "--onnx", str(shipped_onnx[0])], capture_output=True, text=True, timeout=60)
    assert missing.returncode != 0 and "is not a folder" in missing.stderr
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    broken = subprocess.run([sys.executable, "-m", "tadp.cli", "detect-batch", str(cloud_dir), "--out", str(out),
                             "--onnx", str(tmp_path / "broken.onnx")], capture_output=True, text=True, timeout=60)
    assert broken.returncode != 0 and "cannot load" in broken.stderr and len(broken.stderr.splitlines()) == 1


def test_progress_bar_counts_every_cloud_detected(shipped_onnx, cloud_dir, tmp_path):
    class Bar:
        def __init__(self, total):
            self.total, self.count, self.closed = total, 0, False

        def update(self, n):
            self.count += n

        def close(self):
            self.closed = True

    bars = []
    detect_batch(cloud_dir, tmp_path / "out", BatchOptions(str(shipped_onnx[0]), threads=1),
                 progress=lambda total: bars.append(Bar(total)) or bars[-1])
    assert [(b.total, b.count, b.closed) for b in bars] == [(4, 4, True)]  # failures advance it too
