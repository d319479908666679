"""The benchmark's quick mode (what CI runs): every contender measured, stages attributed, service loaded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tadp.bench.run import run_benchmark, to_markdown
from tadp.core.stages import STAGE_NAMES as STAGES
from support import load_frame


def test_quick_benchmark(kitti_dir):
    frames = {"KITTI 000008": load_frame(kitti_dir, "000008")}
    # Medians of three runs on both sides of the sums compared below: with one run each, a burst of the other
    # test worker during either run put the profiled stages at 3.8x the end-to-end time (CI, 2 workers).
    report = run_benchmark("tiny", None, frames, threads=1, repeat=3, quick=True, service_requests=2)
    assert report["gemm_peak_gflops"] == max(report["gemm_peak_measurements_gflops"]) > 1
    # The fp32 peak is the best library's, each library named with its own in the report.
    assert report["gemm_peak_gflops"] == max(report["gemm_peak_by_library_gflops"].values())
    assert all(f"{lib} {v:.0f}" in to_markdown(report) for lib, v in report["gemm_peak_by_library_gflops"].items())
    assert report["int8_gemm_peak_gops"] == max(report["int8_gemm_peak_by_library_gops"].values())
    assert report["int8_gemm_peak_gops"] == max(report["int8_gemm_peak_measurements_gops"])
    assert report["int8_gemm_peak_gops"] > 1 and "int8 GEMM peak" in to_markdown(report)
    flags = Path("/proc/cpuinfo").read_text().split() if Path("/proc/cpuinfo").exists() else []
    assert report["machine"]["isa"] == [f for f in report["machine"]["isa"] if f in flags]  # read, not assumed
    assert report["machine"]["cpu"] in to_markdown(report)
    row = report["clouds"]["KITTI 000008"]
    assert row["points"] == 17238 and row["voxels"] > 1000  # tiny: 51.2 x 51.2 m at 0.2 m voxels
    assert row["onnx_ms"] > 0 and row["eager_ms"] > 0 and row["nms_ms"] >= 0
    assert set(row["onnx_stage_ms"]) == set(STAGES)
    assert row["onnx_stage_ms"]["index maps"] > 0 and row["onnx_stage_ms"]["voxelize"] > 0
    # The profiled stages account for the profiled runs' wall time, measured in the same runs (a slow spell of the
    # other test worker moves both; against the end-to-end time of other runs it put them at 3.5x on CI). A
    # node's kernel time runs inside its run; the sum of per-stage medians may pass the median run a little.
    assert 0.5 * row["onnx_profiled_run_ms"] < sum(row["onnx_stage_ms"].values()) < 1.2 * row["onnx_profiled_run_ms"]
    # Each stage cut out and timed alone by the wall clock: every stage of the graph, together about the whole
    # graph timed by the same rule right before and after them, the slower counting (the cut adds each stage's own
    # session overhead).
    alone = row["onnx_stage_alone_ms"]
    assert set(alone) == set(STAGES) and all(alone[s] > 0 for s in STAGES)
    assert 0.5 * row["onnx_alone_whole_ms"] < sum(alone.values()) < 2 * row["onnx_alone_whole_ms"]
    # Every node onnxruntime runs is attributed, the ones it renamed (NCHWc convs, fusions, reorders) included.
    assert row["onnx_unattributed_ms"] <= 0.02 * sum(row["onnx_stage_ms"].values())
    assert np.isfinite(row["spconv_backbone_ms"]) and row["spconv_backbone_ms"] > 0
    # The sparse backbone's GEMM nodes are part of its time; the real pairs are a part of the executed FLOPs.
    assert 0 < row["sparse_gemm_onnx_ms"] < row["onnx_stage_ms"]["sparse backbone"]
    assert 0 < row["sparse_real_pair_gflop"] < row["gflop"]["sparse backbone"]
    service = report["service"]
    for clients in ("1", "2", "4"):
        s = service[clients]
        assert 0 < s["p50_ms"] <= s["p95_ms"] <= s["p99_ms"] and s["requests_per_s"] > 0
    assert service["peak_rss_mb"] > 50
    assert len(service["mixed_rss_mb"]) == 1 and 50 < service["mixed_rss_mb"][0] <= service["peak_rss_mb"]
    # Every file x runtime x precision that can run here was timed on every frame.
    from tadp.runtime.openvino_backend import openvino_available

    expected = {"f32 onnxruntime f32", "int8 onnxruntime f32"}
    if openvino_available():
        expected |= {f"{f} openvino {p}" for f in ("f32", "int8") for p in ("f32", "bf16")}
    # ... or, for an int8 file OpenVINO cannot compile in bf16 on this CPU (AMX), said why, not crashed; on a
    # CPU without bf16 units both bf16 combinations are refused, saying so.
    from tadp.runtime.openvino_backend import openvino_bf16_supported

    unavailable = report.get("runtimes_unavailable", {})
    assert set(report["runtimes"]) | set(unavailable) == expected and not set(report["runtimes"]) & set(unavailable)
    if openvino_bf16_supported():
        assert set(unavailable) <= {"int8 openvino bf16"} and all("OpenVINO cannot compile" in why
                                                                    for why in unavailable.values())
    elif openvino_available():
        assert set(unavailable) == {"f32 openvino bf16", "int8 openvino bf16"}
        assert all("has no bf16 units" in why for why in unavailable.values())
    assert all(ms["KITTI 000008"] > 0 for ms in report["runtimes"].values())
    if openvino_available():  # OpenVINO's node counters, every node attributed to a stage
        assert set(report["openvino_stages"]) == ({"f32", "bf16"} if openvino_bf16_supported() else {"f32"})
        for precision, stages in report["openvino_stages"].items():
            per_stage = stages["stage_ms"]["KITTI 000008"]
            assert set(per_stage) == set(STAGES) and per_stage["index maps"] > 0 and per_stage["neck"] > 0
            assert stages["unattributed_ms"]["KITTI 000008"] <= 0.02 * sum(per_stage.values())
            # Against the profiled runs' own wall time: OpenVINO's node counters add up to 1.35-1.45x it here
            # (AVX2 EPYC, 1 thread, three runs of the worker), so the band is wider than onnxruntime's.
            ms = stages["run_ms"]["KITTI 000008"]
            assert 0.5 * ms < sum(per_stage.values()) < 2 * ms
    if openvino_available():  # the int8 file's stages too, so its dense network's rate against the int8 peak
        int8_stages = report["openvino_int8_stages"]["stage_ms"]["KITTI 000008"]
        assert set(int8_stages) == set(STAGES) and int8_stages["neck"] > 0 and int8_stages["head"] > 0
        assert report["openvino_int8_stages"]["unattributed_ms"]["KITTI 000008"] <= 0.02 * sum(int8_stages.values())
        dense = sum(row["gflop"][s] for s in ("neck", "head"))
        rate = dense / ((int8_stages["neck"] + int8_stages["head"]) / 1e3)
        assert f"| {rate:.0f} | {100 * rate / report['int8_gemm_peak_gops']:.0f}% |" in to_markdown(report)
    table = to_markdown(report)
    assert "onnxruntime ms" in table and "index maps" in table and "requests/s" in table
    assert "GFLOP/s on real pairs" in table and "onnxruntime ms (stage alone)" in table
    assert "int8 onnxruntime f32" in table and all(f"Not timed, `{c}`" in table for c in unavailable)
    # Each combination's arithmetic rate against its own precision's peak: the int8 file's against the int8 peak.
    gflop = sum(row["gflop"].values())
    rate = gflop / (report["runtimes"]["int8 onnxruntime f32"]["KITTI 000008"] / 1e3)
    assert "Executed arithmetic rate" in table
    assert f"{rate:.0f} ({100 * rate / report['int8_gemm_peak_gops']:.0f}%)" in table
    assert ("openvino bf16 ms" in table) == openvino_bf16_supported()
    # Every other combination's boxes before NMS held against the float32 file's in onnxruntime (the figures on a
    # trained model: test_runtimes.py); the untrained tiny model scores none above its threshold, and says so.
    agreement = report["pre_nms_agreement"]
    assert set(agreement) == set(report["runtimes"]) - {"f32 onnxruntime f32"}
    assert all(a["matched"] <= a["total"] for a in agreement.values())
    if not any(a["total"] for a in agreement.values()):
        assert "none to compare, the float32 file scores no box above its score threshold" in table
    else:
        assert "Boxes before NMS against the float32 file in onnxruntime, over the same clouds" in table


OPENPCDET_CFGS = Path(__file__).resolve().parents[2] / "shared" / "reference" / "openpcdet" / "cfgs" / "kitti_models"


@pytest.mark.skipif(not OPENPCDET_CFGS.is_dir(), reason=f"OpenPCDet's configs are not at {OPENPCDET_CFGS}")
def test_openpcdet_config_benchmark(kitti_dir):
    """A user's OpenPCDet model through the same report: float32 and int8 on every runtime, per stage, both files'
    stages on OpenVINO; PointPillars has no sparse backbone to hold against spconv, and no service is loaded."""
    from tadp.bench.run import openpcdet_benchmark
    from tadp.runtime.openvino_backend import openvino_available

    frames = {"KITTI 000008": load_frame(kitti_dir, "000008"), "KITTI 000001": load_frame(kitti_dir, "000001")}
    report = openpcdet_benchmark(OPENPCDET_CFGS / "pointpillar.yaml", None, frames, threads=1, repeat=1, quick=True)
    assert report["preset"] == "pointpillar" and report["openpcdet_config"].endswith("pointpillar.yaml")
    row = report["clouds"]["KITTI 000008"]
    assert list(report["clouds"]) == ["KITTI 000008"] and "service" not in report  # quick: the first frame only
    assert "spconv_backbone_ms" not in row
    # The pillar net and its scatter are the sparse backbone's stage; the 2-D backbone is the neck.
    assert row["onnx_stage_ms"]["sparse backbone"] > 0 and row["gflop"]["neck"] > 10 * row["gflop"]["head"] > 0
    assert {"f32 onnxruntime f32", "int8 onnxruntime f32"} <= set(report["runtimes"])
    assert all(ms["KITTI 000008"] > 0 for ms in report["runtimes"].values())
    table = to_markdown(report)
    assert "OpenPCDet config `pointpillar.yaml` (untrained weights: timing only)" in table
    # Its int8 file's boxes before NMS against its float32 file's, the report for a user's model.
    assert "int8 onnxruntime f32" in report["pre_nms_agreement"] and "Boxes before NMS" in table
    if openvino_available():
        int8_stages = report["openvino_int8_stages"]["stage_ms"]["KITTI 000008"]
        assert int8_stages["neck"] > 0 and "The dense network" in table
    with pytest.raises(ValueError, match="5 point columns"):
        openpcdet_benchmark(OPENPCDET_CFGS.parent / "nuscenes_models" / "cbgs_voxel0075_res3d_centerpoint.yaml",
                            None, frames)


def test_pre_nms_agreement_by_hand():
    """The reference's best boxes per frame, each matched once among the other's twice as many best, at BEV IoU
    >= 0.5 and the same class; the absolute score differences of the pairs."""
    from tadp.bench.runtimes import pre_nms_agreement

    def frame(xs, scores, labels):
        boxes = np.array([[x, 0, -1, 4, 2, 1.5, 0] for x in xs], np.float32)
        return boxes, np.array(scores, np.float32), np.array(labels, np.int64)

    # Top 3 of the reference: x = 0 (found 0.2 m off, 0.05 lower), x = 10 (the other's is 3 m off: BEV IoU 1/7)
    # and x = 20 (the other's is another class); x = 30 scores too low to count.
    reference = frame([0, 10, 20, 30], [0.9, 0.8, 0.7, 0.1], [0, 0, 0, 0])
    other = frame([0.2, 13, 20, 30], [0.85, 0.8, 0.75, 0.99], [0, 0, 1, 0])
    a = pre_nms_agreement([reference], [other], top=3)
    assert (a["matched"], a["total"]) == (1, 3) and a["worst_score_difference"] == pytest.approx(0.05)
    # top 1: the other's two best (x = 30, 0.2) still hold x = 0; ranked third, it is not looked for.
    assert pre_nms_agreement([reference], [other], top=1)["matched"] == 1
    late = frame([30, 40, 0], [0.99, 0.98, 0.5], [0, 0, 0])
    b = pre_nms_agreement([reference], [late], top=1)
    assert (b["matched"], b["total"], b["worst_score_difference"]) == (0, 1, None)


def test_both_gemm_forms_compute_the_sparse_convolution():
    """The per-tap form that bench-ops times against the exported one: both against a numpy loop."""
    import numpy as np

    from tadp.bench.gemm_forms import time_forms

    rng = np.random.default_rng(0)
    features = rng.standard_normal((50, 3)).astype(np.float32)
    neighbors = rng.integers(0, 51, (40, 27)).astype(np.int32)  # 50 marks an absent neighbour
    neighbors[5] = 50  # a site with no neighbour at all
    weight = rng.standard_normal((27, 3, 4)).astype(np.float32)
    report = time_forms(features, neighbors, weight, threads=1, repeat=1)
    expected = np.zeros((40, 4))
    for m in range(40):
        for k in range(27):
            if neighbors[m, k] < 50:
                expected[m] += features[neighbors[m, k]] @ weight[k]
    from tadp.bench.gemm_forms import all_taps_graph, per_tap_graph
    from tadp.runtime.session import create_session

    padded = np.concatenate([features, np.zeros((1, 3), np.float32)])
    for model in (all_taps_graph(weight), per_tap_graph(weight, 50)):
        out = create_session(model, 1).run(None, {"features": padded, "neighbors": neighbors})[0]
        np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    assert report["max_abs_diff"] < 1e-4 and report["real_pairs"] == int((neighbors < 50).sum())


def test_service_comparison_times_each_setup(shipped_onnx, kitti_dir):
    """tadp bench-serve's measurement on the plain service (the Ray set-ups run the same code path), /detect and
    the Open Inference Protocol on the same server: every client count timed over every cloud and round (each
    request answered 200, or the run fails), and the rate is requests over the time they took."""
    from tadp.bench.service_load import compare_services

    frame = load_frame(kitti_dir, "000008")
    results = compare_services(str(shipped_onnx[0]), [frame[:5000], frame], {"plain": ([], 1)}, rounds=2,
                               protocols=("detect", "v2"))
    assert set(results) == {"plain", "plain, v2"}
    for rows in results.values():
        assert set(rows) == {"1", "4"}
        for row in rows.values():
            assert row["requests"] == 2 * 2  # two clouds, two rounds
            # one client posts one request at a time: the rate cannot exceed one over the median latency by much
            assert 0 < row["requests_per_s"] and row["p50_ms"] > 0
        assert rows["1"]["requests_per_s"] <= 2 * 1000 / rows["1"]["p50_ms"]


def test_stage_times_are_the_median_run_without_the_warm_up():
    """Each stage's time is its median over the timed runs: the warm-up run does not count, and one run caught in
    a slow spell does not move the result (the mean would: 10 -> 40 ms here)."""
    from tadp.bench.ort_profile import nodes_time, stage_times

    def run(start: float) -> dict:
        return {"cat": "Session", "name": "model_run", "ts": start, "dur": 90}

    def node(name: str, start: float, ms: float) -> dict:
        return {"cat": "Node", "name": f"{name}_kernel_time", "ts": start, "dur": ms * 1e3}

    stage_of_node = {"scatter": "voxelize", "gemm_a": "sparse backbone", "gemm_b": "sparse backbone"}
    events = [run(0), node("scatter", 1, 500.0), node("gemm_a", 2, 500.0)]  # the warm-up
    for start, voxelize, gemm in ((100, 2.0, 10.0), (200, 3.0, 100.0), (300, 4.0, 10.0)):  # run 2 in a slow spell
        events += [run(start), node("scatter", start + 1, voxelize), node("gemm_a", start + 2, gemm / 2),
                   node("gemm_b", start + 3, gemm / 2), node("renamed", start + 4, 1.0)]
    stage_ms, unattributed = stage_times(events, stage_of_node)
    assert stage_ms["voxelize"] == 3.0 and stage_ms["sparse backbone"] == 10.0 and unattributed == 1.0
    assert set(stage_ms) == set(STAGES) and stage_ms["neck"] == 0.0
    # One run only (no warm-up to drop): that run counts.
    stage_ms, _ = stage_times(events[:3], stage_of_node)
    assert stage_ms["voxelize"] == 500.0
    # A set of nodes (the sparse GEMMs) by the same rule: summed within each run, the median over the runs.
    assert nodes_time(events, {"gemm_a"}) == 5.0 and nodes_time(events, {"gemm_a", "scatter"}) == 9.0
    assert nodes_time(events, set()) == 0.0 and nodes_time(events[:3], {"gemm_a"}) == 500.0


def test_stages_cut_out_of_the_graph_chain_back_into_it(shipped_onnx, kitti_dir):
    """The cuts that ``stage_alone_ms`` times: every computing node of the profiled graph lies in exactly one of
    them, each reads only the graph's input and earlier stages, and run one after another, each fed what the
    earlier ones returned, they give the whole graph's boxes, scores and labels (two real frames; the file was
    exported with a generated cloud)."""
    import onnx

    from tadp.bench.ort_profile import _stage_of_cut_nodes, stage_cuts, stage_subgraphs
    from tadp.runtime.session import create_session

    path = shipped_onnx[0].with_suffix(".unsimplified.onnx")
    original = onnx.load(str(path))
    cuts = stage_cuts(original)
    assert list(cuts) == list(STAGES)  # the shipped model has every stage, in order
    constant = {i.name for i in original.graph.initializer}
    computing = []
    for node in original.graph.node:
        if all(not i or i in constant for i in node.input):
            constant.update(node.output)
        else:
            computing.append(node.name)
    subgraphs, feeding = stage_subgraphs(original)
    in_cuts = [n.name for model, _ in subgraphs.values() for n in model.graph.node
               if not all(not i or i in constant for i in n.input)]
    assert sorted(in_cuts) == sorted(computing)  # a partition: none left out, none in two cuts
    stage_of_node = _stage_of_cut_nodes(original)
    for stage, (model, _) in subgraphs.items():
        assert {stage_of_node[n.name] for n in model.graph.node if n.name in set(computing)} == {stage}
    produced = {"points"}
    for stage, (inputs, outputs) in cuts.items():
        assert set(inputs) <= produced, stage
        produced |= set(outputs)

    whole = create_session(str(path), 1)
    parts = {stage: create_session(model.SerializeToString(), 1) for stage, (model, _) in subgraphs.items()}
    fed = create_session(feeding.SerializeToString(), 1)
    assert len(fed.get_outputs()) > len(whole.get_outputs())  # it also returns what the cuts read
    for frame in ("000004", "000008"):
        points = load_frame(kitti_dir, frame)
        values = {"points": points}
        for stage, session in parts.items():
            names = [o.name for o in session.get_outputs()]
            values.update(zip(names, session.run(None, {t: values[t] for t in cuts[stage][0]})))
        expected = dict(zip([o.name for o in whole.get_outputs()], whole.run(None, {"points": points})))
        assert len(expected["boxes"]) > 0
        for name, array in expected.items():
            np.testing.assert_allclose(values[name], array, rtol=1e-5, atol=1e-5, err_msg=f"{frame} {name}")


def test_a_fast_stage_gets_more_runs_and_its_median():
    """``stage_median_ms``: a stage that fits the budget many times is run up to the cap (here 21 timed runs of a
    1 ms stage, one of them in a 'slow spell' that the median ignores); a slow one gets the runs asked for."""
    import time

    from tadp.core.timing import stage_median_ms

    calls = []

    def stage(ms: float, slow_call: int = -1):
        def run():
            calls.append(1)
            time.sleep((ms * 40 if len(calls) == slow_call else ms) / 1e3)
        return run

    assert 0.9 < stage_median_ms(stage(1.0, slow_call=5), repeat=3) < 10.0
    assert len(calls) == 1 + 21  # one untimed run, then the cap
    calls.clear()
    stage_median_ms(stage(60.0), repeat=3, budget_ms=100.0)
    assert len(calls) == 1 + 3  # 100 ms fits one 60 ms run: the three asked for
    calls.clear()
    stage_median_ms(stage(10.0), repeat=3, budget_ms=100.0)
    assert 1 + 3 <= len(calls) <= 1 + 10  # about 100 / 10 runs (sleep overshoots, so maybe fewer)


def test_int8_gemm_yardstick_computes_the_exact_integer_product():
    """The int8 peak times a GEMM that is right: onnxruntime's MatMulInteger against numpy's int64 product of the
    zero-point-shifted operands, bit for bit, on odd sizes (kernel edges) and an empty batch, with the yardstick's
    7-bit weights (full-range ones saturate int16 pair sums on CPUs without VNNI)."""
    from tadp.bench.peak import int8_gemm_peak, int8_gemm_session

    rng = np.random.default_rng(0)
    session, weights = int8_gemm_session(37, 19, threads=1)
    for m in (0, 1, 5, 64):
        a = rng.integers(0, 256, (m, 37), dtype=np.uint8)
        expected = (a.astype(np.int64) - 128) @ weights.astype(np.int64)
        (y,) = session.run(None, {"a": a})
        assert y.dtype == np.int32 and y.shape == (m, 19)
        np.testing.assert_array_equal(y, expected)
    assert int8_gemm_peak(1, repeat=2, sizes=(128,)) > 0.1
    # OpenVINO's yardstick graph: the float input quantized to uint8, times the dequantized 7-bit weights.
    from tadp.bench.peak import _qdq_gemm_graph, int8_gemm_peaks
    from tadp.runtime.openvino_backend import openvino_available
    from tadp.runtime.session import create_session

    x = rng.uniform(-6, 6, (9, 37)).astype(np.float32)
    (y,) = create_session(_qdq_gemm_graph(weights).SerializeToString(), 1).run(None, {"a": x})
    levels = np.clip(np.rint(x / np.float32(0.05)) + 128, 0, 255) - 128
    np.testing.assert_allclose(y, (levels * 0.05) @ (weights * 0.01), rtol=1e-5, atol=1e-4)
    peaks = int8_gemm_peaks(1, repeat=2, sizes=(128,))
    assert set(peaks) == {"onnxruntime"} | ({"openvino"} if openvino_available() else set())


def test_float_gemm_yardstick_in_every_library():
    """The fp32 peak is the best of torch, onnxruntime and OpenVINO (where installed), each timing a product that
    is right: the ONNX graph they run against numpy's."""
    from tadp.bench.peak import _float_gemm_graph, gemm_peak, gemm_peaks
    from tadp.runtime.openvino_backend import openvino_available
    from tadp.runtime.session import create_session
    from onnx import numpy_helper

    model, feed = _float_gemm_graph(48)
    (y,) = create_session(model.SerializeToString(), 1).run(None, feed)
    weights = numpy_helper.to_array(model.graph.initializer[0])
    np.testing.assert_allclose(y, feed["a"].astype(np.float64) @ weights, rtol=1e-4, atol=1e-3)
    peaks = gemm_peaks(1, repeat=2, sizes=(128,))
    assert set(peaks) == {"torch", "onnxruntime"} | ({"openvino"} if openvino_available() else set())
    assert all(v > 0.1 for v in peaks.values()) and gemm_peak(1, repeat=2, sizes=(128,)) > 0.1


def test_a_peak_is_each_librarys_best_size(monkeypatch):
    """Every library times every size and keeps its fastest rate: with each product taking 1 ms whatever its size
    (a stand-in clock), the largest size's rate is each library's peak, in both precisions."""
    import tadp.bench.peak as peak

    monkeypatch.setattr(peak, "best_ms", lambda fn, repeat, warmup=0: 1.0)
    monkeypatch.setattr(peak, "_openvino_best_ms", lambda model, x, threads, repeat: 1.0)
    rate = 2 * 96 ** 3 / 1e-3 / 1e9
    assert all(v == pytest.approx(rate) for v in peak.gemm_peaks(1, sizes=(96, 32, 64)).values())
    assert all(v == pytest.approx(rate) for v in peak.int8_gemm_peaks(1, sizes=(32, 96)).values())


def test_run_peaks_are_shared_by_every_section():
    """One machine, one yardstick per precision: each section of a run reads against the best peak any of them
    measured (each library's best too), its own measurements kept; a report without an int8 peak stays without."""
    from tadp.bench.run import share_run_peaks

    fast = {"gemm_peak_gflops": 400.0, "gemm_peak_measurements_gflops": [400.0, 350.0],
            "gemm_peak_by_library_gflops": {"torch": 180.0, "onnxruntime": 400.0},
            "int8_gemm_peak_gops": 900.0, "int8_gemm_peak_by_library_gops": {"onnxruntime": 900.0}}
    slow = {"gemm_peak_gflops": 300.0, "gemm_peak_measurements_gflops": [280.0, 300.0],
            "gemm_peak_by_library_gflops": {"torch": 190.0, "onnxruntime": 300.0},
            "int8_gemm_peak_gops": 1300.0, "int8_gemm_peak_by_library_gops": {"onnxruntime": 1300.0}}
    plain = {"gemm_peak_gflops": 100.0}
    share_run_peaks([fast, slow, plain])
    assert fast["gemm_peak_gflops"] == slow["gemm_peak_gflops"] == plain["gemm_peak_gflops"] == 400.0
    assert fast["int8_gemm_peak_gops"] == slow["int8_gemm_peak_gops"] == 1300.0 and "int8_gemm_peak_gops" not in plain
    assert slow["gemm_peak_by_library_gflops"] == {"torch": 190.0, "onnxruntime": 400.0}
    assert slow["gemm_peak_measurements_gflops"] == [280.0, 300.0]  # its own, kept
