"""``tadp bench``: the performance picture in one run, same weights and threads for every contender.

* per stage (voxelize, index maps, sparse backbone, neck, head, decode, NMS) and end to end: onnxruntime with
  the ONNX file, PyTorch eager with the same model, and for the sparse backbone real spconv (one thread: its
  CPU kernels are wrong with more) and our ops in PyTorch;
* FLOPs per stage and achieved GFLOP/s against this machine's fp32 GEMM peak, measured in the same run;
* cost against the work: full sweeps range-cropped to 5k..120k points, with active voxels;
* the service: latency percentiles and requests per second at 1, 2 and 4 concurrent clients against a real
  uvicorn process, and its peak resident memory.

onnxruntime runs in a spawned process that does no torch compute (PyTorch's OpenMP threads keep spinning after
a torch op and slow onnxruntime in the same process). Per-stage onnxruntime times come from its profiler on an
unsimplified copy of the graph, whose nodes keep the exporter's stack traces; each node is attributed to the
stage whose source file produced it.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

__all__ = ["run_benchmark", "to_markdown", "median_ms"]

STAGES = ("voxelize", "index maps", "sparse backbone", "neck", "head", "decode")


def _stage_of(stack: str) -> str:
    """The stage of a node, from the innermost project frame of its stack trace (file and code line; the
    exporter records frames down to module ``forward`` calls, so map construction shows as the
    ``self.index_map(x)`` line of the sparse conv)."""
    lines = stack.splitlines()
    frames = [(lines[i].strip(), lines[i + 1].strip() if i + 1 < len(lines) else "")
              for i in range(len(lines)) if lines[i].strip().startswith("File ")]
    for where, code in reversed(frames):
        if "voxelizer.py" in where:
            return "voxelize"
        if "index_maps.py" in where or "index_map(" in code:
            return "index maps"
        if "/sparse/" in where or "sparse_backbone.py" in where:
            return "sparse backbone"
        if any(name in where for name in ("tfra.py", "msfa.py", "tadp_neck.py", "second_neck.py", "layers.py")):
            return "neck"
        if "heads.py" in where or "deform_conv.py" in where:
            return "head"
        if "box_coder.py" in where or ("detector.py" in where and "decode" in where):
            return "decode"
    return "decode"


def median_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in ms over ``repeat`` runs after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def _onnx_worker(production: str, profiling: str, clouds: dict, threads: int, repeat: int) -> dict:
    """Runs in a spawned process: end-to-end times of the production file, per-stage times of the profiled one."""
    import onnx
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(production, options, providers=["CPUExecutionProvider"])
    out = {"end_to_end_ms": {}, "stage_ms": {}}
    for name, points in clouds.items():
        out["end_to_end_ms"][name] = median_ms(lambda: session.run(None, {"points": points}), repeat)
    graph = onnx.load(profiling)
    stage_of_node = {}
    for node in graph.graph.node:
        stack = next((p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.stack_trace"), "")
        stage_of_node[node.name] = _stage_of(stack)
    for name, points in clouds.items():
        profiled = ort.SessionOptions()
        profiled.intra_op_num_threads = threads
        profiled.enable_profiling = True
        profiled.profile_file_prefix = os.path.join(tempfile.gettempdir(), f"tadp_profile_{os.getpid()}")
        s = ort.InferenceSession(profiling, profiled, providers=["CPUExecutionProvider"])
        for _ in range(1 + repeat):
            s.run(None, {"points": points})
        events = json.load(open(s.end_profiling()))
        totals = dict.fromkeys(STAGES, 0.0)
        for event in events:
            if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                node = event["name"][: -len("_kernel_time")]
                totals[stage_of_node.get(node, "decode")] += event["dur"] / 1e3
        out["stage_ms"][name] = {k: v / (1 + repeat) for k, v in totals.items()}
    return out


def _gemm_peak(threads: int) -> float:
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    ms = median_ms(lambda: a @ b, 5, warmup=2)
    return 2 * 2048 ** 3 / (ms / 1e3) / 1e9


def _spconv_backbone(ours):
    """The same VoxelBackBone8x built from real spconv modules, with our weights (the keys are identical)."""
    import spconv.pytorch as spconv
    import torch
    from torch import nn

    def convert(module):
        from tadp.models.ops import sparse as ours_sp

        if isinstance(module, ours_sp.SparseSequential):
            return spconv.SparseSequential(*[convert(m) for m in module._modules.values()])
        for ours_cls, ref_cls in ((ours_sp.SubMConv3d, spconv.SubMConv3d), (ours_sp.SparseConv3d, spconv.SparseConv3d)):
            if type(module) is ours_cls:
                g = module.geometry
                return ref_cls(module.in_channels, module.out_channels, g.kernel_size, stride=g.stride,
                               padding=g.padding, dilation=g.dilation, bias=module.bias is not None,
                               indice_key=module.indice_key)
        return module

    class Backbone(nn.Module):
        def __init__(self):
            super().__init__()
            for name in ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out"):
                setattr(self, name, convert(getattr(ours, name)))

        def forward(self, x):
            for name in ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out"):
                x = getattr(self, name)(x)
            return x

    ref = Backbone()
    ref.load_state_dict(ours.state_dict())
    return ref.eval(), spconv


def _serve_and_load(onnx_path: str, frame: np.ndarray, threads: int, requests: int) -> dict:
    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, TADP_MODEL_PATH=onnx_path, TADP_PORT=str(port), TADP_THREADS=str(threads),
               TADP_MAX_CONCURRENCY="8", TADP_LOG="warning")
    process = subprocess.Popen([sys.executable, "-m", "tadp.cli", "serve"], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    peak = [0.0]
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            try:
                for line in Path(f"/proc/{process.pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        peak[0] = int(line.split()[1]) / 1024
            except OSError:
                pass
            time.sleep(0.2)

    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        else:
            raise RuntimeError("the benchmark server did not become ready")
        threading.Thread(target=watch, daemon=True).start()
        body = frame.tobytes()
        results = {}
        for clients in (1, 2, 4):
            latencies: list[float] = []

            def client():
                with httpx.Client(timeout=300) as c:
                    for _ in range(requests):
                        start = time.perf_counter()
                        r = c.post(base + "/detect", content=body, headers={"Content-Type": "application/octet-stream"})
                        latencies.append((time.perf_counter() - start) * 1e3)
                        assert r.status_code == 200, r.text

            start = time.perf_counter()
            workers = [threading.Thread(target=client) for _ in range(clients)]
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            elapsed = time.perf_counter() - start
            q = np.percentile(latencies, [50, 95, 99])
            results[str(clients)] = {"p50_ms": q[0], "p95_ms": q[1], "p99_ms": q[2],
                                     "requests_per_s": len(latencies) / elapsed}
        results["peak_rss_mb"] = peak[0]
        return results
    finally:
        stop.set()
        process.terminate()
        process.wait(timeout=60)


def run_benchmark(preset: str, checkpoint: str | None, frames: dict[str, np.ndarray], threads: int = 2,
                  repeat: int = 5, quick: bool = False, service_requests: int = 10) -> dict:
    import torch

    from tadp.models import build_model
    from tadp.models.info import stage_costs
    from tadp.runtime.nms import rotated_nms

    from .onnx_export import export_onnx

    torch.set_num_threads(threads)
    model = build_model(preset, checkpoint)
    report: dict = {"preset": preset, "checkpoint": checkpoint, "threads": threads, "repeat": repeat,
                    "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                                "python": platform.python_version()},
                    "command": "tadp bench" + (" --quick" if quick else "")}
    report["gemm_peak_gflops"] = _gemm_peak(threads)
    first = next(iter(frames))
    frame_points = frames[first]
    # Scaling clouds: the largest frame cropped to growing radii.
    biggest = max(frames.values(), key=len)
    radius = np.hypot(biggest[:, 0], biggest[:, 1])
    order = np.argsort(radius)
    sizes = [5000, 20000, 60000, 120000] if not quick else [5000]
    scale_clouds = {f"{n // 1000}k points": biggest[order[:min(n, len(order))]] for n in sizes}
    clouds = {**frames, **scale_clouds}

    with tempfile.TemporaryDirectory() as tmp:
        production, profiling = str(Path(tmp) / "model.onnx"), str(Path(tmp) / "profiling.onnx")
        export_onnx(model, production, frame_points, checkpoint=checkpoint)
        export_onnx(model, profiling, frame_points, checkpoint=checkpoint, simplify=False)
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            onnx_times = pool.submit(_onnx_worker, production, profiling, clouds, threads, repeat).result()

        rows = {}
        for name, points in clouds.items():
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
                   "eager_stage_ms": {k: costs[k2].milliseconds for k, k2 in (
                       ("voxelize", "voxelizer"), ("sparse backbone", "sparse backbone"), ("neck", "neck"),
                       ("head", "head"), ("decode", "decode"))},
                   "gflop": {k: c.flops / 1e9 for k, c in costs.items()}}
            row["speedup_onnx_vs_eager"] = eager / row["onnx_ms"]
            if name in frames:
                row["spconv_backbone_ms"], row["ours_torch_backbone_1thread_ms"] = _backbone_vs_spconv(
                    model, features, indices, repeat)
            rows[name] = row
        report["clouds"] = rows
        if not quick or service_requests:
            report["service"] = _serve_and_load(production, frame_points, threads, service_requests)
    return report


def _backbone_vs_spconv(model, features, indices, repeat):
    import torch

    from tadp.models.ops import sparse as ours_sp

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        try:
            ref, spconv = _spconv_backbone(model.backbone_3d)
        except ImportError:
            return float("nan"), float("nan")
        shape = model.backbone_3d.sparse_shape
        with torch.no_grad():
            t_ref = median_ms(lambda: ref(spconv.SparseConvTensor(features, indices, shape, 1)), repeat)
            t_ours = median_ms(lambda: model.backbone_3d(ours_sp.SparseConvTensor(features, indices, shape, 1)),
                                repeat)
        return t_ref, t_ours
    finally:
        torch.set_num_threads(previous)


def to_markdown(report: dict) -> str:
    peak = report["gemm_peak_gflops"]
    lines = [f"Machine: {report['machine']['cores']} cores ({report['machine']['cpu']}); preset "
             f"`{report['preset']}`; {report['threads']} threads for every contender (spconv: 1); medians of "
             f"{report['repeat']} runs; command `{report['command']}`. Measured fp32 GEMM peak: {peak:.0f} GFLOP/s.",
             "", "| cloud | points | voxels | onnxruntime ms | PyTorch eager ms | speed-up | NMS ms | "
                 "spconv backbone (1 thr) ms | our backbone, torch (1 thr) ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["clouds"].items():
        sp = r.get("spconv_backbone_ms")
        ours = r.get("ours_torch_backbone_1thread_ms")
        lines.append(f"| {name} | {r['points']} | {r['voxels']} | {r['onnx_ms']:.0f} | {r['eager_ms']:.0f} | "
                     f"{r['speedup_onnx_vs_eager']:.2f}x | {r['nms_ms']:.1f} | "
                     f"{'-' if sp is None else f'{sp:.0f}'} | {'-' if ours is None else f'{ours:.0f}'} |")
    lines += ["", "Per stage (ms; GFLOP executed; achieved GFLOP/s in onnxruntime):", "",
              "| cloud | stage | onnxruntime ms | PyTorch eager ms | GFLOP | onnxruntime GFLOP/s | % of GEMM peak |",
              "|---|---|---|---|---|---|---|"]
    flop_key = {"voxelize": "voxelizer", "sparse backbone": "sparse backbone", "neck": "neck", "head": "head",
                "decode": "decode"}
    for name, r in report["clouds"].items():
        for stage in STAGES:
            onnx_ms = r["onnx_stage_ms"].get(stage, 0.0)
            eager = r["eager_stage_ms"].get(stage)
            gflop = r["gflop"].get(flop_key.get(stage, ""), 0.0)
            rate = gflop / (onnx_ms / 1e3) if onnx_ms > 0 and gflop else 0.0
            lines.append(f"| {name} | {stage} | {onnx_ms:.1f} | {'-' if eager is None else f'{eager:.1f}'} | "
                         f"{gflop:.2f} | {rate:.0f} | {100 * rate / peak:.0f}% |")
    if "service" in report:
        s = report["service"]
        lines += ["", f"Service (real uvicorn process, one frame per request; peak RSS {s['peak_rss_mb']:.0f} MB):",
                  "", "| clients | p50 ms | p95 ms | p99 ms | requests/s |", "|---|---|---|---|---|"]
        for clients in ("1", "2", "4"):
            c = s[clients]
            lines.append(f"| {clients} | {c['p50_ms']:.0f} | {c['p95_ms']:.0f} | {c['p99_ms']:.0f} | "
                         f"{c['requests_per_s']:.2f} |")
    return "\n".join(lines)
