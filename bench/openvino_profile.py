"""OpenVINO timings per stage: its per-node counters (``PERF_COUNT``) on the unsimplified copy of the graph, each
node of the graph OpenVINO runs attributed to a row of :data:`tadp.core.stages.STAGES`.

OpenVINO fuses and renames what it compiles: a node it runs lists the file's nodes it was made of
(``originalLayersNames``), and a node of its own making (a layout reorder, a constant, a shape computation) takes the
stage of what feeds it, else of what it feeds, as :func:`tadp.bench.ort_profile.stage_of_optimized_nodes` does for
onnxruntime. Run it in a spawned process that does no torch compute (see :mod:`tadp.bench.ort_profile`)."""

from __future__ import annotations

import statistics
import time

import numpy as np

from tadp.core.stages import STAGE_NAMES

from .ort_profile import stage_of_file_nodes

__all__ = ["stage_of_compiled_nodes", "openvino_stage_worker"]


def stage_of_compiled_nodes(runtime_model, stage_of_file_node: dict[str, str]) -> dict[str, str]:
    """Stage of every node of OpenVINO's runtime model (``CompiledModel.get_runtime_model()``) by friendly name."""
    ops = list(runtime_model.get_ordered_ops())
    resolved: dict[str, str] = {}
    for op in ops:
        info = op.get_rt_info()
        names = [op.get_friendly_name()]
        if "originalLayersNames" in info:
            names += [n for n in info["originalLayersNames"].astype(str).split(",") if n]
        stage = next((stage_of_file_node[n] for n in names if n in stage_of_file_node), None)
        if stage is not None:
            resolved[op.get_friendly_name()] = stage
    consumers: dict[str, list] = {}
    for op in ops:
        for i in range(op.get_input_size()):
            consumers.setdefault(op.input_value(i).get_node().get_friendly_name(), []).append(op)
    for _ in range(8):  # chains of OpenVINO's own nodes (reorder -> reshape -> reorder)
        changed = False
        for op in ops:
            name = op.get_friendly_name()
            if name in resolved:
                continue
            feeding = [op.input_value(i).get_node().get_friendly_name() for i in range(op.get_input_size())]
            fed = [c.get_friendly_name() for c in consumers.get(name, [])]
            stage = next((resolved[n] for n in feeding + fed if n in resolved), None)
            if stage is not None:
                resolved[name] = stage
                changed = True
        if not changed:
            break
    return resolved


def openvino_stage_worker(profiling: str, clouds: dict[str, np.ndarray], threads: int, repeat: int,
                          precisions: tuple[str, ...] | None = None) -> dict:
    """``{precision: {"stage_ms": {cloud: {stage: ms}}, "unattributed_ms": {cloud: ms}, "run_ms": {cloud: ms}}}``:
    the median over ``repeat`` runs after one warm-up of each stage's summed node time, and of the wall time of
    those same profiled runs (``run_ms``: what the stages add up to, measured in the same window, so a slow spell
    of the machine moves both). ``precisions``: by default f32, and bf16 where this CPU runs it."""
    import onnx

    from tadp.runtime.openvino_backend import compile_for_cpu, openvino_bf16_supported

    if precisions is None:
        precisions = ("f32", "bf16") if openvino_bf16_supported() else ("f32",)

    of_node, of_tensor = stage_of_file_nodes(onnx.load(profiling, load_external_data=False))
    stage_of_file_node = {**of_tensor, **of_node}
    out: dict = {}
    for precision in precisions:
        compiled = compile_for_cpu(profiling, threads, precision, profile=True).compiled
        stage_of_node = stage_of_compiled_nodes(compiled.get_runtime_model(), stage_of_file_node)
        request = compiled.create_infer_request()
        result = {"stage_ms": {}, "unattributed_ms": {}, "run_ms": {}}
        for name, points in clouds.items():
            request.infer({"points": points})  # warm-up
            runs, walls = [], []
            for _ in range(repeat):
                start = time.perf_counter()
                request.infer({"points": points})
                walls.append((time.perf_counter() - start) * 1e3)
                totals, unattributed = dict.fromkeys(STAGE_NAMES, 0.0), 0.0
                for node in request.profiling_info:
                    ms = node.real_time.total_seconds() * 1e3
                    stage = stage_of_node.get(node.node_name)
                    if stage is None:
                        unattributed += ms
                    else:
                        totals[stage] += ms
                runs.append((totals, unattributed))
            result["stage_ms"][name] = {s: statistics.median(r[0][s] for r in runs) for s in STAGE_NAMES}
            result["unattributed_ms"][name] = statistics.median(r[1] for r in runs)
            result["run_ms"][name] = statistics.median(walls)
        out[precision] = result
    return out
