"""The benchmark's quick mode (what CI runs): every contender measured, stages attributed, service loaded."""

from __future__ import annotations

import numpy as np

from tadp.bench.run import run_benchmark, to_markdown
from tadp.core.stages import STAGE_NAMES as STAGES
from support import load_frame


def test_quick_benchmark(kitti_dir):
    frames = {"KITTI 000008": load_frame(kitti_dir, "000008")}
    report = run_benchmark("tiny", None, frames, threads=1, repeat=1, quick=True, service_requests=2)
    assert report["gemm_peak_gflops"] > 1
    row = report["clouds"]["KITTI 000008"]
    assert row["points"] == 17238 and row["voxels"] > 1000  # tiny: 51.2 x 51.2 m at 0.2 m voxels
    assert row["onnx_ms"] > 0 and row["eager_ms"] > 0 and row["nms_ms"] >= 0
    assert set(row["onnx_stage_ms"]) == set(STAGES)
    assert row["onnx_stage_ms"]["index maps"] > 0 and row["onnx_stage_ms"]["voxelize"] > 0
    # The profiled stages account for the graph's time (profiling adds overhead, so allow a wide band).
    assert 0.3 * row["onnx_ms"] < sum(row["onnx_stage_ms"].values()) < 3 * row["onnx_ms"]
    # Every node onnxruntime runs is attributed, the ones it renamed (NCHWc convs, fusions, reorders) included.
    assert row["onnx_unattributed_ms"] <= 0.02 * sum(row["onnx_stage_ms"].values())
    assert np.isfinite(row["spconv_backbone_ms"]) and row["spconv_backbone_ms"] > 0
    service = report["service"]
    for clients in ("1", "2", "4"):
        s = service[clients]
        assert 0 < s["p50_ms"] <= s["p95_ms"] <= s["p99_ms"] and s["requests_per_s"] > 0
    assert service["peak_rss_mb"] > 50
    assert len(service["mixed_rss_mb"]) == 1 and 50 < service["mixed_rss_mb"][0] <= service["peak_rss_mb"]
    # Every file x runtime x precision that can run here was timed on every frame.
    from tadp.runtime.openvino_backend import openvino_available

    expected = {"fp32 onnxruntime f32", "int8 onnxruntime f32"}
    if openvino_available():
        expected |= {f"{f} openvino {p}" for f in ("fp32", "int8") for p in ("f32", "bf16")}
    assert set(report["runtimes"]) == expected
    assert all(ms["KITTI 000008"] > 0 for ms in report["runtimes"].values())
    table = to_markdown(report)
    assert "onnxruntime ms" in table and "index maps" in table and "requests/s" in table
    assert "int8 onnxruntime f32" in table
