"""``tadp bench``'s report as markdown (``artifacts/bench.md``)."""

from __future__ import annotations

from tadp.core.stages import STAGE_NAMES

__all__ = ["peak_sources", "to_markdown"]


def to_markdown(report: dict) -> str:
    """Every section the report has data for, in order: machine and end-to-end table, stages, the sparse
    backbone's GEMMs, runtimes, OpenVINO's stages, the service."""
    lines = _summary(report) + _stages(report) + _sparse_gemms(report)
    if "runtimes" in report:
        lines += _runtimes(report)
    if "openvino_stages" in report:
        lines += _openvino_stages(report)
    if "openvino_int8_stages" in report:
        lines += _dense_rates(report)
    if "service" in report:
        lines += _service(report["service"])
    return "\n".join(lines)


def _summary(report: dict) -> list[str]:
    peak = report["gemm_peak_gflops"]
    both = report.get("gemm_peak_measurements_gflops")
    measured = peak_sources(report.get("gemm_peak_by_library_gflops"), _before_after(both))
    isa = ", ".join(report["machine"].get("isa", [])) or "none of those listed"
    model = (f"OpenPCDet config `{report['openpcdet_config'].rsplit('/', 1)[-1]}`"
             + ("" if report.get("checkpoint") else " (untrained weights: timing only)")
             if "openpcdet_config" in report else f"preset `{report['preset']}`")
    lines = [f"Machine: {report['machine']['cores']} cores ({report['machine']['cpu']}; {isa}); {model}; "
             f"{report['threads']} threads for every contender (spconv: 1); medians of "
             f"{report['repeat']} runs; command `{report['command']}`. Measured fp32 GEMM peak: {peak:.0f} GFLOP/s"
             f"{measured}" + (f"; int8 GEMM peak: {report['int8_gemm_peak_gops']:.0f} GOP/s"
                              + peak_sources(report.get("int8_gemm_peak_by_library_gops"), _before_after(
                                  report.get("int8_gemm_peak_measurements_gops")))
                              if "int8_gemm_peak_gops" in report else "") + ".",
             "", "| cloud | points | voxels | onnxruntime ms | PyTorch eager ms | speed-up | NMS ms | "
                 "spconv backbone (1 thr) ms | our backbone, torch (1 thr) ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["clouds"].items():
        sp = r.get("spconv_backbone_ms")
        ours = r.get("ours_torch_backbone_1thread_ms")
        lines.append(f"| {name} | {r['points']} | {r['voxels']} | {r['onnx_ms']:.0f} | {r['eager_ms']:.0f} | "
                     f"{r['speedup_onnx_vs_eager']:.2f}x | {r['nms_ms']:.1f} | "
                     f"{'-' if sp is None else f'{sp:.0f}'} | {'-' if ours is None else f'{ours:.0f}'} |")
    return lines


def _before_after(measurements: list[float] | None) -> str:
    return f"this section measured {measurements[0]:.0f} before and {measurements[1]:.0f} after its timings" \
        if measurements else ""


def peak_sources(peaks: dict | None, more: str = "") -> str:
    """`` (the best of torch 179, onnxruntime 313; more)``: a peak's best measurement in each library (over the
    run, where :func:`tadp.bench.run.share_run_peaks` shared them), and ``more``."""
    parts = (["the best of " + ", ".join(f"{lib} {v:.0f}" for lib, v in peaks.items())] if peaks else []) + \
        ([more] if more else [])
    return f" ({'; '.join(parts)})" if parts else ""


def _stages(report: dict) -> list[str]:
    peak = report["gemm_peak_gflops"]
    lines = ["", "Per stage (ms; GFLOP executed; achieved GFLOP/s in onnxruntime, on the profiler's time). onnxruntime "
                 "twice: the profiler's node times within whole-graph runs, and the stage cut out of the graph and "
                 "timed alone by the wall clock, as each eager stage is timed:", "",
             "| cloud | stage | onnxruntime ms (profiler) | onnxruntime ms (stage alone) | PyTorch eager ms | "
             "alone / eager | GFLOP | onnxruntime GFLOP/s | % of GEMM peak |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["clouds"].items():
        alone_ms = r.get("onnx_stage_alone_ms", {})
        for stage in STAGE_NAMES:
            onnx_ms = r["onnx_stage_ms"].get(stage, 0.0)
            alone, eager = alone_ms.get(stage), r["eager_stage_ms"].get(stage)
            gflop = r["gflop"].get(stage, 0.0)
            rate = gflop / (onnx_ms / 1e3) if onnx_ms > 0 and gflop else 0.0
            ratio = f"{alone / eager:.2f}x" if alone and eager else "-"
            lines.append(f"| {name} | {stage} | {onnx_ms:.1f} | {'-' if alone is None else f'{alone:.1f}'} | "
                         f"{'-' if eager is None else f'{eager:.1f}'} | {ratio} | {gflop:.2f} | {rate:.0f} | "
                         f"{100 * rate / peak:.0f}% |")
    return lines


def _sparse_gemms(report: dict) -> list[str]:
    peak = report["gemm_peak_gflops"]
    lines = ["", "Sparse backbone in onnxruntime: its GEMM nodes apart from the gathers that build their rows; GFLOP/s "
                 "on the FLOPs the GEMMs execute (every tap, empty ones multiply a zero row) and on the real "
                 "neighbour pairs only (what spconv executes):", "",
             "| cloud | stage ms | GEMM nodes ms | gathers and the rest ms | GEMM GFLOP | GEMM GFLOP/s | % of GEMM peak "
             "| real-pair GFLOP | GFLOP/s on real pairs |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["clouds"].items():
        stage_ms, gemm_ms = r["onnx_stage_ms"].get("sparse backbone", 0.0), r.get("sparse_gemm_onnx_ms", 0.0)
        gflop, real = r["gflop"].get("sparse backbone", 0.0), r.get("sparse_real_pair_gflop", 0.0)
        rate = gflop / (gemm_ms / 1e3) if gemm_ms > 0 else 0.0
        real_rate = real / (gemm_ms / 1e3) if gemm_ms > 0 else 0.0
        lines.append(f"| {name} | {stage_ms:.1f} | {gemm_ms:.1f} | {stage_ms - gemm_ms:.1f} | {gflop:.2f} | "
                     f"{rate:.0f} | {100 * rate / peak:.0f}% | {real:.2f} | {real_rate:.0f} |")
    return lines


def _runtimes(report: dict) -> list[str]:
    combos = report["runtimes"]
    clouds = list(next(iter(combos.values()))) if combos else []
    base = combos.get("f32 onnxruntime f32", {})
    lines = ["", "File x runtime x precision (graph end to end, ms; speed-up against the float32 file in "
                 "onnxruntime):", "", "| cloud | " + " | ".join(combos) + " |", "|---|" + "---|" * len(combos)]
    for cloud in clouds:
        cells = [f"{ms[cloud]:.0f} ({base[cloud] / ms[cloud]:.2f}x)" if cloud in base else f"{ms[cloud]:.0f}"
                 for ms in combos.values()]
        lines.append(f"| {cloud} | " + " | ".join(cells) + " |")
    for combo, why in report.get("runtimes_unavailable", {}).items():
        lines += ["", f"Not timed, `{combo}`: {why}"]
    return lines + _pre_nms_agreement(report) + _arithmetic_rates(report, combos, clouds)


def _pre_nms_agreement(report: dict) -> list[str]:
    """How far each combination's boxes before NMS are from the float32 file's in onnxruntime, on the frames."""
    from .runtimes import PRE_NMS_TOP

    agreement = report.get("pre_nms_agreement") or {}
    if not agreement:
        return []
    if not any(a["total"] for a in agreement.values()):
        return ["", "Boxes before NMS against the float32 file in onnxruntime: none to compare, the float32 file "
                    "scores no box above its score threshold on these clouds" + (" (untrained weights)" if not
                                                                              report.get("checkpoint") else "") + "."]
    lines = ["", f"Boxes before NMS against the float32 file in onnxruntime, over the same clouds: its {PRE_NMS_TOP} "
                 f"best-scored boxes per cloud, each matched one to one with one of the combination's "
                 f"{2 * PRE_NMS_TOP} best at BEV IoU >= 0.5 and the same class; score differences over the "
                 "matched pairs:", "", "| combination | boxes matched | worst score difference | mean score difference |",
             "|---|---|---|---|"]
    for combo, a in agreement.items():
        worst, mean = a["worst_score_difference"], a["mean_score_difference"]
        lines.append(f"| {combo} | {a['matched']}/{a['total']} ({100 * a['matched'] / max(a['total'], 1):.1f}%) | "
                     + (f"{worst:.4f} | {mean:.4f} |" if worst is not None else "- | - |"))
    return lines


def _arithmetic_rates(report: dict, combos: dict, clouds: list[str]) -> list[str]:
    """Each combination's executed arithmetic rate end to end (the model's GFLOP over the graph's time, so every
    non-arithmetic node counts against it) and the share of its own precision's measured peak: the fp32 GEMM peak
    for the float32 file at f32, the int8 GEMM peak for the int8 file (its arithmetic runs in int8 at either
    OpenVINO precision); bf16 has no measured peak here."""
    peaks = {"f32": report.get("gemm_peak_gflops"), "int8": report.get("int8_gemm_peak_gops")}
    lines = ["", "Executed arithmetic rate, graph end to end (GOP/s; share of the peak of the precision that runs "
                 "the arithmetic):", "", "| cloud | GFLOP | " + " | ".join(combos) + " |",
             "|---|---|" + "---|" * len(combos)]
    for cloud in clouds:
        gflop = sum(report["clouds"].get(cloud, {}).get("gflop", {}).values())
        cells = []
        for combo, ms in combos.items():
            file, _, precision = combo.split()
            rate = gflop / (ms[cloud] / 1e3)
            peak = peaks["int8"] if file == "int8" else (peaks["f32"] if precision == "f32" else None)
            cells.append(f"{rate:.0f}" + (f" ({100 * rate / peak:.0f}%)" if peak else ""))
        lines.append(f"| {cloud} | {gflop:.1f} | " + " | ".join(cells) + " |")
    return lines


def _openvino_stages(report: dict) -> list[str]:
    precisions = report["openvino_stages"]
    lines = ["", "OpenVINO per stage (float32 file; ms, median of the node counters over the timed runs; "
                 "onnxruntime's from the table above):", "",
             "| cloud | stage | onnxruntime f32 ms | " + " | ".join(f"openvino {p} ms" for p in precisions) + " |",
             "|---|---|---|" + "---|" * len(precisions)]
    for cloud in next(iter(precisions.values()))["stage_ms"]:
        for stage in STAGE_NAMES:
            onnx_ms = report["clouds"].get(cloud, {}).get("onnx_stage_ms", {}).get(stage)
            cells = [f"{p['stage_ms'][cloud][stage]:.1f}" for p in precisions.values()]
            lines.append(f"| {cloud} | {stage} | {'-' if onnx_ms is None else f'{onnx_ms:.1f}'} | "
                         + " | ".join(cells) + " |")
    return lines


# The stages whose arithmetic is dense convolution (TFRA, MSFA, TADH; a BEV backbone and head in other models).
DENSE_STAGES = ("neck", "head")


def _dense_rates(report: dict) -> list[str]:
    """The dense network's arithmetic rate on OpenVINO, each file against the peak of the precision that runs
    its arithmetic: the float32 file at f32 against the fp32 GEMM peak, the int8 file against the int8 peak."""
    f32, int8 = report["openvino_stages"]["f32"]["stage_ms"], report["openvino_int8_stages"]["stage_ms"]
    fp32_peak, int8_peak = report["gemm_peak_gflops"], report.get("int8_gemm_peak_gops")
    lines = ["", f"The dense network ({' + '.join(DENSE_STAGES)}) on OpenVINO, from its node counters: the float32 "
                 "file at f32 against the fp32 GEMM peak, the int8 file (its arithmetic in int8) against the int8 "
                 "GEMM peak:", "",
             "| cloud | GFLOP | float32 file ms | GFLOP/s | % of fp32 peak | int8 file ms | GOP/s | % of int8 peak | "
             "int8 speed-up |", "|---|---|---|---|---|---|---|---|---|"]
    for cloud, stages in int8.items():
        gflop = sum(report["clouds"].get(cloud, {}).get("gflop", {}).get(s, 0.0) for s in DENSE_STAGES)
        ms8 = sum(stages[s] for s in DENSE_STAGES)
        ms32 = sum(f32.get(cloud, {}).get(s, 0.0) for s in DENSE_STAGES)
        rate8, rate32 = gflop / (ms8 / 1e3), gflop / (ms32 / 1e3)
        share8 = f"{100 * rate8 / int8_peak:.0f}%" if int8_peak else "-"
        lines.append(f"| {cloud} | {gflop:.1f} | {ms32:.1f} | {rate32:.0f} | {100 * rate32 / fp32_peak:.0f}% | "
                     f"{ms8:.1f} | {rate8:.0f} | {share8} | {ms32 / ms8:.2f}x |")
    return lines


def _service(s: dict) -> list[str]:
    lines = ["", f"Service (real uvicorn process, one frame per request, default settings; peak RSS "
                 f"{s['peak_rss_mb']:.0f} MB):",
             "", "| clients | p50 ms | p95 ms | p99 ms | requests/s |", "|---|---|---|---|---|"]
    for clients in ("1", "2", "4"):
        c = s[clients]
        lines.append(f"| {clients} | {c['p50_ms']:.0f} | {c['p95_ms']:.0f} | {c['p99_ms']:.0f} | "
                     f"{c['requests_per_s']:.2f} |")
    if "mixed_rss_mb" in s:
        lines += ["", f"Resident memory after each round of {s['mixed_requests_per_round']} requests from 4 "
                      f"clients over mixed cloud sizes (every frame whole, halved, at a tenth): "
                      + " / ".join(f"{mb:.0f}" for mb in s["mixed_rss_mb"]) + " MB."]
    return lines
