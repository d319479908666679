"""``tadp bench``: the performance picture in one run, same weights and threads for every contender.

* per stage (voxelize, index maps, sparse backbone, neck, head, decode, NMS) and end to end: onnxruntime with
  the ONNX file, PyTorch eager with the same model, and for the sparse backbone real spconv (one thread: its
  CPU kernels are wrong with more) and our ops in PyTorch;
* FLOPs per stage and achieved GFLOP/s against this machine's fp32 GEMM peak, measured in the same run; for the
  sparse backbone also its GEMM nodes alone, on the FLOPs they execute and on the real neighbour pairs only;
* cost against the work: full sweeps range-cropped to 5k..120k points, with active voxels;
* the file x runtime x precision: float32 and int8 files on onnxruntime and OpenVINO (f32, bf16), end to end, and
  the float32 file on OpenVINO per stage (its node counters, :mod:`tadp.bench.openvino_profile`);
* the service: latency percentiles and requests per second at 1, 2 and 4 concurrent clients against a real
  uvicorn process, and its peak resident memory.

onnxruntime runs in a spawned process that does no torch compute (PyTorch's OpenMP threads keep spinning after
a torch op and slow onnxruntime in the same process). Per-stage onnxruntime times come from an unsimplified copy
of the graph, whose nodes keep the exporter's stack traces: each node is attributed to the stage whose source file
produced it. Two figures per stage: the profiler's node times within whole-graph runs (they carry the profiler's
cost per node, which weighs on stages of many small integer nodes), and the stage cut out of the graph and timed
alone by the wall clock, as the eager stages are timed.
"""

from __future__ import annotations

import os
import platform
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .service_load import serve_and_load
from .openvino_profile import openvino_stage_worker
from .peak import gemm_peaks, int8_gemm_peaks
from .ort_profile import onnx_worker
from .report import to_markdown
from .runtimes import runtime_worker
from .spconv_twin import backbone_vs_spconv
from tadp.core.timing import median_ms

__all__ = ["run_benchmark", "openpcdet_benchmark", "share_run_peaks", "to_markdown", "median_ms"]


# The instruction sets that set this machine's float32, bf16 and int8 speeds (the benchmark's hosts have differed
# in exactly these between sessions).
_ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def machine_description() -> dict:
    """CPU model, core count, Python, and which of :data:`_ISA_FLAGS` the CPU has (from ``/proc/cpuinfo``
    where there is one)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
            "isa": [f for f in _ISA_FLAGS if f in flags]}


def run_benchmark(preset: str, checkpoint: str | None, frames: dict[str, np.ndarray], threads: int = 2,
                  repeat: int = 5, quick: bool = False, service_requests: int = 10, runtimes: bool = True,
                  model=None, scaling: bool = True) -> dict:
    """The whole report of one preset: the GEMM peak before and after, onnxruntime's end-to-end and per-stage
    times (and every runtime x precision with ``runtimes``), PyTorch eager and spconv per cloud, the service.

    ``model``: a model built elsewhere (a user's OpenPCDet config, :func:`openpcdet_benchmark`) in place of
    ``preset``'s, which then only names it; ``scaling``: also the largest frame cut to growing radii."""
    import torch

    from tadp.export.onnx_export import export_onnx
    from tadp.models import build_model

    torch.set_num_threads(threads)
    model = build_model(preset, checkpoint) if model is None else model
    report: dict = {"preset": preset, "checkpoint": checkpoint, "threads": threads, "repeat": repeat,
                    "machine": machine_description(),
                    "command": "tadp bench" + (" --quick" if quick else "")}
    peaks_before, int8_before = gemm_peaks(threads), int8_gemm_peaks(threads)
    frame_points = next(iter(frames.values()))
    clouds = {**frames, **(_scaling_clouds(frames, quick) if scaling else {})}
    with tempfile.TemporaryDirectory() as tmp:
        production, profiling = str(Path(tmp) / "model.onnx"), str(Path(tmp) / "profiling.onnx")
        export_onnx(model, production, frame_points, checkpoint=checkpoint, unsimplified_copy=profiling)
        files = {"f32": production}
        if runtimes:
            from tadp.export.quantize import calibration_clouds, quantize_int8, real_calibration_clouds

            # The int8 file as make card exports it: generated scans plus the adaptation frames where present.
            adapt = os.environ.get("TADP_ADAPT_DIR")
            real = real_calibration_clouds(adapt)[0] if adapt and not quick else []
            files["int8"] = str(Path(tmp) / "model.int8.onnx")
            calibration = calibration_clouds(4 if quick else 16) + real
            quantize_int8(production, files["int8"], calibration)
            # The same quantization of the unsimplified copy: its nodes keep the stack traces that name stages.
            files["int8 profiling"] = str(Path(tmp) / "profiling.int8.onnx")
            quantize_int8(profiling, files["int8 profiling"], calibration)
        onnx_times = _runtime_timings(report, files, profiling, clouds, frames, threads, repeat, runtimes)
        report["clouds"] = {name: _cloud_row(model, points, onnx_times, name, name in frames, repeat)
                            for name, points in clouds.items()}
        if service_requests:
            # Mixed sizes for the memory phase: every real frame whole, halved and at a tenth.
            rng = np.random.default_rng(0)
            mixed = [points[rng.permutation(len(points))[:int(len(points) * share)]]
                     for points in frames.values() for share in (1.0, 0.5, 0.1)]
            report["service"] = serve_and_load(production, frame_points, threads, service_requests, mixed,
                                               mixed_rounds=1 if quick else 3)
    # Measured before and after the model's timings: the higher is the machine's peak in this run (a slow spell
    # of the shared host put one measurement at 43 % of the other).
    peaks_after, int8_after = gemm_peaks(threads), int8_gemm_peaks(threads)
    report["gemm_peak_measurements_gflops"] = [max(peaks_before.values()), max(peaks_after.values())]
    report["gemm_peak_by_library_gflops"] = {lib: max(peaks_before[lib], peaks_after[lib]) for lib in peaks_after}
    report["gemm_peak_gflops"] = max(report["gemm_peak_measurements_gflops"])
    report["int8_gemm_peak_measurements_gops"] = [max(int8_before.values()), max(int8_after.values())]
    report["int8_gemm_peak_by_library_gops"] = {lib: max(int8_before[lib], int8_after[lib]) for lib in int8_after}
    report["int8_gemm_peak_gops"] = max(report["int8_gemm_peak_measurements_gops"])
    return report


def openpcdet_benchmark(config: str | Path, checkpoint: str | Path | None, frames: dict[str, np.ndarray],
                        threads: int = 2, repeat: int = 5, quick: bool = False) -> dict:
    """:func:`run_benchmark` for a user's OpenPCDet model (``checkpoint`` None: its fixed-seed initialisation,
    timing only): float32 and int8 files on every runtime, per stage; no service and no range sweep (the presets'
    report has them); with ``quick``, the first frame only. Raises ``ValueError`` for a model that does not read
    the frames' 4 columns (x, y, z, intensity)."""
    from tadp.models.openpcdet import build_model_from_openpcdet

    model = build_model_from_openpcdet(config, checkpoint)
    if model.config.point_features != 4:
        raise ValueError(f"the model reads {model.config.point_features} point columns; the benchmark's KITTI "
                         "frames have 4 (x, y, z, intensity)")
    if quick:
        frames = dict(list(frames.items())[:1])
    report = run_benchmark(Path(config).stem, None if checkpoint is None else str(checkpoint), frames,
                           threads=threads, repeat=repeat, quick=quick, service_requests=0, model=model,
                           scaling=False)
    report["openpcdet_config"] = str(config)
    return report


# (a report's peak, its figure per library), per precision
_PEAKS = (("gemm_peak_gflops", "gemm_peak_by_library_gflops"), ("int8_gemm_peak_gops", "int8_gemm_peak_by_library_gops"))


def share_run_peaks(reports: list[dict]) -> None:
    """One machine, one peak per precision: every report of a run gets the best that any of them measured (each
    library's best too), in place; its own measurements stay under theirs. A section measured only in a slow
    spell of the shared host otherwise reads against a low yardstick: one run's SECOND section measured fp32
    304 GFLOP/s where the sections before it measured 370-411, and put its dense network at 128 % of that."""
    for peak, libraries in _PEAKS:
        measured = [r for r in reports if peak in r]
        if not measured:
            continue
        best = max(r[peak] for r in measured)
        per_library: dict[str, float] = {}
        for r in measured:
            for lib, value in r.get(libraries, {}).items():
                per_library[lib] = max(per_library.get(lib, 0.0), value)
        for r in measured:
            r[peak] = best
            if per_library:
                r[libraries] = dict(per_library)


def _scaling_clouds(frames: dict[str, np.ndarray], quick: bool) -> dict[str, np.ndarray]:
    """The largest frame cropped to growing radii: ``{"5k points": ..., ...}``."""
    biggest = max(frames.values(), key=len)
    order = np.argsort(np.hypot(biggest[:, 0], biggest[:, 1]))
    sizes = [5000, 20000, 60000, 120000] if not quick else [5000]
    return {f"{n // 1000}k points": biggest[order[:min(n, len(order))]] for n in sizes}


def _runtime_timings(report: dict, files: dict, profiling: str, clouds: dict, frames: dict, threads: int,
                     repeat: int, runtimes: bool) -> dict:
    """onnxruntime's times in a spawned process (:func:`onnx_worker`, returned); with ``runtimes``, every file
    x runtime x precision and OpenVINO's stages into ``report``."""
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        onnx_times = pool.submit(onnx_worker, files["f32"], profiling, clouds, threads, repeat).result()
        if runtimes:
            from tadp.runtime.openvino_backend import openvino_available

            timed = {k: v for k, v in files.items() if k in ("f32", "int8")}
            report["runtimes"], unavailable, report["pre_nms_agreement"] = pool.submit(
                runtime_worker, timed, frames, threads, repeat).result()
            if unavailable:
                report["runtimes_unavailable"] = unavailable
            if openvino_available():
                report["openvino_stages"] = pool.submit(openvino_stage_worker, profiling, frames, threads,
                                                        repeat).result()
                if "int8 profiling" in files:  # its arithmetic runs in int8 under OpenVINO's f32
                    report["openvino_int8_stages"] = pool.submit(openvino_stage_worker, files["int8 profiling"],
                                                                 frames, threads, repeat, ("f32",)).result()["f32"]
    return onnx_times


def _cloud_row(model, points: np.ndarray, onnx_times: dict, name: str, real: bool, repeat: int) -> dict:
    """One cloud's row: PyTorch eager end to end and per stage, NMS, FLOPs, onnxruntime's times; for a real
    frame also the sparse backbone against spconv."""
    import torch

    from tadp.core.nms import rotated_nms
    from tadp.models.info import sparse_pair_flops, stage_costs

    tensor = torch.from_numpy(points)
    costs = {c.name: c for c in stage_costs(model, tensor)}
    with torch.no_grad():
        features, coords = model.voxelize(tensor)
        indices = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)
        eager = median_ms(lambda: model.predict(tensor), repeat)
        boxes, scores, _ = (t.numpy() for t in model.predict(tensor))
    nms_ms = median_ms(lambda: rotated_nms(boxes, scores, model.config.post.nms_iou,
                                            model.config.post.max_detections), repeat)
    row = {"points": len(points), "voxels": int(len(features)), "eager_ms": eager,
           "onnx_ms": onnx_times["end_to_end_ms"][name], "nms_ms": nms_ms,
           "onnx_stage_ms": onnx_times["stage_ms"][name],
           "onnx_profiled_run_ms": onnx_times["profiled_run_ms"][name],
           "onnx_stage_alone_ms": onnx_times["stage_alone_ms"][name],
           "onnx_alone_whole_ms": onnx_times["alone_whole_ms"][name],
           "onnx_unattributed_ms": onnx_times["unattributed_ms"][name],
           "eager_stage_ms": {stage: c.milliseconds for stage, c in costs.items()},
           "gflop": {k: c.flops / 1e9 for k, c in costs.items()},
           "sparse_gemm_onnx_ms": onnx_times["sparse_gemm_ms"][name],
           "sparse_real_pair_gflop": sparse_pair_flops(model, tensor) / 1e9}
    row["speedup_onnx_vs_eager"] = eager / row["onnx_ms"]
    if real and model.backbone_3d is not None:  # PointPillars has no sparse backbone to hold against spconv
        row["spconv_backbone_ms"], row["ours_torch_backbone_1thread_ms"] = backbone_vs_spconv(
            model, features, indices, repeat)
    return row
