"""onnxruntime timings, end to end and per stage: the profiler's node times on an unsimplified copy of the graph,
each node attributed by its exporter stack trace to a row of :data:`tadp.core.stages.STAGES`.

Run it in a spawned process that does no torch compute: PyTorch's OpenMP threads keep spinning after a torch
op and slow onnxruntime down in the same process."""

from __future__ import annotations

import bisect
import json
import os
import statistics
import tempfile
from pathlib import Path

from tadp.core.stages import STAGE_NAMES, stage_of_stack
from tadp.runtime.session import create_session

from tadp.core.timing import median_ms, stage_median_ms

__all__ = ["onnx_worker", "stage_of_file_nodes", "stage_of_optimized_nodes", "stage_times", "nodes_time",
           "stage_cuts", "stage_subgraphs", "GEMM_OPS"]

# The node types onnxruntime runs a sparse convolution's GEMM as (a MatMul by a constant kernel becomes FusedGemm
# with the shift and ReLU, or stays MatMul).
GEMM_OPS = frozenset({"MatMul", "FusedGemm", "Gemm", "FusedMatMul"})


def _stack_trace(node) -> str:
    """The exporter's stack trace of an ONNX node ("" where it recorded none)."""
    return next((p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.stack_trace"), "")


def stage_of_file_nodes(original) -> tuple[dict[str, str], dict[str, str]]:
    """Stage of every node of the exported graph (by name) and of every tensor (by its producer), from the
    exporter's stack traces."""
    stage_of_node, stage_of_tensor = {}, {}
    for node in original.graph.node:
        stage_of_node[node.name] = stage_of_stack(_stack_trace(node))
        for tensor in node.output:
            stage_of_tensor[tensor] = stage_of_node[node.name]
    return stage_of_node, stage_of_tensor


def stage_of_optimized_nodes(original, optimized) -> dict[str, str]:
    """Stage of every node of the graph onnxruntime runs (``optimized``), from the exporter's stack traces in
    ``original``.

    onnxruntime renames what it rewrites: a Conv re-laid out to NCHWc becomes ``<output>_nchwc``, fusions and
    common-subexpression merges get new names, and it inserts layout reorders. A node keeps the stage of the
    original node of the same name, else of the original producer of the tensor it is named after or of one of
    its outputs (``_nchwc`` removed),
    else of what feeds it in the optimised graph (a layout reorder in front of a convolution, of the
    convolution it feeds). Without this, every renamed node would land in one bucket."""
    stage_of_node, stage_of_tensor = stage_of_file_nodes(original)
    resolved: dict[str, str] = {}
    for node in optimized.graph.node:
        if node.name in stage_of_node:
            resolved[node.name] = stage_of_node[node.name]
            continue
        for name in (node.name, *node.output):  # an NCHWc conv is named after the original's output
            key = name.removesuffix("_nchwc")
            if key in stage_of_tensor:
                resolved[node.name] = stage_of_tensor[key]
                break
    producer = {t: n for n in optimized.graph.node for t in n.output}
    consumers: dict[str, list] = {}
    for n in optimized.graph.node:
        for t in n.input:
            consumers.setdefault(t, []).append(n)
    for _ in range(8):  # propagate through chains of renamed nodes (reorder -> conv -> reorder)
        changed = False
        for node in optimized.graph.node:
            if node.name in resolved:
                continue
            feeding = [producer[t] for t in node.input if t in producer]
            fed = [c for t in node.output for c in consumers.get(t, [])]
            from_inputs = [stage_of_tensor[t] for t in node.input if t in stage_of_tensor]
            stages = []
            for group in ((fed, feeding) if node.op_type == "ReorderInput" else (feeding, fed)):
                stages += [resolved[n.name] for n in group if n.name in resolved]
            stages = ([] if node.op_type == "ReorderInput" else from_inputs) + stages + from_inputs
            if stages:
                resolved[node.name] = stages[0]
                changed = True
        if not changed:
            break
    return resolved


def _stage_of_cut_nodes(original) -> dict[str, str]:
    """Stage of every node for cutting the graph: as :func:`stage_of_file_nodes`, except that a node without a
    project frame (shape arithmetic the exporter shares) goes with the earliest stage that reads it, not with
    decoding, so that no stage reads what a later stage computes."""
    stage_of_node = {node.name: stage_of_stack(_stack_trace(node), default=None) for node in original.graph.node}
    readers: dict[str, list[str]] = {}
    for node in original.graph.node:
        for tensor in node.input:
            readers.setdefault(tensor, []).append(node.name)
    for node in reversed(original.graph.node):  # readers come later in topological order: already placed
        if stage_of_node[node.name] is None:
            stages = [stage_of_node[r] for tensor in node.output for r in readers.get(tensor, [])]
            stage_of_node[node.name] = min(stages, key=STAGE_NAMES.index) if stages else "decode"
    return stage_of_node


def stage_cuts(original) -> dict[str, tuple[list[str], list[str]]]:
    """Where each stage of the graph begins and ends: ``{stage: (inputs, outputs)}``, the tensors its nodes read
    from another stage's nodes or the graph's input, and the tensors of its own that another stage's nodes read or
    the graph returns. Tensors computed from constants alone are not cut at (a cut stage recomputes the ones it
    needs). Stages without nodes are left out; in :data:`STAGE_NAMES` order, each stage reads only the graph's
    input and earlier stages."""
    stage_of_node = _stage_of_cut_nodes(original)
    stage_of_tensor = {t: stage_of_node[n.name] for n in original.graph.node for t in n.output}
    graph_inputs = {i.name for i in original.graph.input}
    constant = {i.name for i in original.graph.initializer}
    for node in original.graph.node:  # nodes are in topological order
        if all(not i or i in constant for i in node.input):
            constant.update(node.output)
    cuts: dict[str, tuple[list[str], list[str]]] = {}
    for node in original.graph.node:
        stage = stage_of_node[node.name]
        inputs, _ = cuts.setdefault(stage, ([], []))
        for tensor in node.input:
            if not tensor or tensor in constant or tensor in inputs:
                continue
            if tensor in graph_inputs or stage_of_tensor[tensor] != stage:
                inputs.append(tensor)
                _, producer_outputs = cuts.setdefault(stage_of_tensor.get(tensor, ""), ([], []))
                if tensor not in producer_outputs:
                    producer_outputs.append(tensor)
    for output in original.graph.output:
        stage = stage_of_tensor.get(output.name)
        if stage is not None and output.name not in cuts[stage][1]:
            cuts[stage][1].append(output.name)
    cuts.pop("", None)  # the graph's input, produced by no stage
    return {stage: cuts[stage] for stage in STAGE_NAMES if stage in cuts and cuts[stage][1]}


def stage_subgraphs(original) -> tuple[dict, object]:
    """Each stage cut out of ``original`` as a graph of its own (``{stage: (ModelProto, inputs)}``), and a copy of
    ``original`` that also returns every tensor a cut reads, to feed the cuts with."""
    import onnx
    from onnx.utils import Extractor

    cuts = stage_cuts(original)
    extractor = Extractor(original)
    subgraphs = {stage: (extractor.extract_model(inputs, outputs), inputs) for stage, (inputs, outputs) in cuts.items()}
    graph_inputs = {i.name for i in original.graph.input}
    returned = {o.name for o in original.graph.output}
    types = {v.name: v.type for v in extractor.model.graph.value_info}
    feeding = onnx.ModelProto()
    feeding.CopyFrom(original)
    for tensor in dict.fromkeys(t for inputs, _ in cuts.values() for t in inputs):
        if tensor not in graph_inputs and tensor not in returned:
            output = feeding.graph.output.add(name=tensor)
            if tensor in types:  # where shape inference could not type it, onnxruntime does
                output.type.CopyFrom(types[tensor])
    return subgraphs, feeding


def _stage_alone_ms(original, clouds: dict, threads: int, repeat: int) -> dict:
    """``({cloud: {stage: ms}}, {cloud: ms})``: each stage cut out of the graph and timed alone by the wall clock
    (the median of :func:`stage_median_ms`, the eager stages' rule), fed what the whole graph computed for it;
    and the whole graph timed by the same rule right before and right after them, the slower counting (what
    the stages add up to, in the same window: a busy spell of the machine during the stages, measured on CI,
    put one stage alone above the whole graph timed after it). Unlike the profiler's node times it carries no
    per-node profiling cost, and it is timed as the eager stages are: one stage at a time."""
    subgraphs, feeding = stage_subgraphs(original)
    feeder = create_session(feeding.SerializeToString(), threads)
    whole = create_session(original.SerializeToString(), threads)
    names = [o.name for o in feeder.get_outputs()]
    sessions = {stage: (create_session(model.SerializeToString(), threads), inputs)
                for stage, (model, inputs) in subgraphs.items()}
    out, whole_ms = {}, {}
    for name, points in clouds.items():
        values = dict(zip(names, feeder.run(None, {"points": points})), points=points)
        out[name] = dict.fromkeys(STAGE_NAMES, 0.0)
        before = stage_median_ms(lambda: whole.run(None, {"points": points}), repeat)
        for stage, (session, inputs) in sessions.items():
            feeds = {tensor: values[tensor] for tensor in inputs}
            out[name][stage] = stage_median_ms(lambda: session.run(None, feeds), repeat)
        whole_ms[name] = max(before, stage_median_ms(lambda: whole.run(None, {"points": points}), repeat))
    return out, whole_ms


def onnx_worker(production: str, profiling: str, clouds: dict, threads: int, repeat: int) -> dict:
    """Runs in a spawned process: end-to-end times of the production file, per-stage times of the profiled one
    (the profiler's node times, with the wall time of those profiled runs: ``profiled_run_ms``; and each stage
    cut out and timed alone: ``stage_alone_ms``, with the whole graph timed alike: ``alone_whole_ms``),
    and the time of the sparse backbone's GEMM nodes alone (``sparse_gemm_ms``: the rest of that stage is the
    gathers that build their rows)."""
    import onnx

    session = create_session(production, threads)
    out = {"end_to_end_ms": {}, "stage_ms": {}}
    for name, points in clouds.items():
        out["end_to_end_ms"][name] = median_ms(lambda: session.run(None, {"points": points}), repeat)
    original = onnx.load(profiling)
    optimized_path = os.path.join(tempfile.gettempdir(), f"tadp_optimized_{os.getpid()}.onnx")
    create_session(profiling, threads, optimized_path=optimized_path)
    optimized = onnx.load(optimized_path, load_external_data=False)
    stage_of_node = stage_of_optimized_nodes(original, optimized)
    Path(optimized_path).unlink()
    sparse_gemms = {node.name for node in optimized.graph.node
                    if node.op_type in GEMM_OPS and stage_of_node.get(node.name) == "sparse backbone"}
    out["stage_alone_ms"], out["alone_whole_ms"] = _stage_alone_ms(original, clouds, threads, repeat)
    out["unattributed_ms"], out["sparse_gemm_ms"], out["profiled_run_ms"] = {}, {}, {}
    for name, points in clouds.items():
        s = create_session(profiling, threads,
                           profile_prefix=os.path.join(tempfile.gettempdir(), f"tadp_profile_{os.getpid()}"))
        for _ in range(1 + repeat):
            s.run(None, {"points": points})
        profile = Path(s.end_profiling())
        events = json.loads(profile.read_text())
        profile.unlink()
        out["stage_ms"][name], out["unattributed_ms"][name] = stage_times(events, stage_of_node)
        out["sparse_gemm_ms"][name] = nodes_time(events, sparse_gemms)
        out["profiled_run_ms"][name] = profiled_run_ms(events)
    return out


def _timed_runs(events: list[dict]) -> list[float]:
    """Start times of the runs that count: all but the first (a warm-up: first allocations, kernel set-up);
    with one run only, that run."""
    starts = sorted(e["ts"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run")
    return starts[1:] if len(starts) > 1 else starts[:1] or [0]


def profiled_run_ms(events: list[dict]) -> float:
    """The median wall time of the timed runs (as :func:`stage_times`) of one profiled session: what its stage
    times add up to, measured in the same window, so a slow spell of the machine moves both alike."""
    timed = set(_timed_runs(events))
    return statistics.median([e["dur"] / 1e3 for e in events
                              if e.get("cat") == "Session" and e["name"] == "model_run" and e["ts"] in timed] or [0.0])


def _kernel_events(events: list[dict], timed: list[float]):
    """``(run index, node name, ms)`` of every node kernel event of a timed run."""
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time") and event["ts"] >= timed[0]:
            yield (bisect.bisect_right(timed, event["ts"]) - 1, event["name"][: -len("_kernel_time")],
                   event["dur"] / 1e3)


def nodes_time(events: list[dict], nodes: set[str]) -> float:
    """The median over the timed runs (as :func:`stage_times`) of the summed kernel milliseconds of ``nodes``."""
    timed = _timed_runs(events)
    per_run = [0.0 for _ in timed]
    for run, name, ms in _kernel_events(events, timed):
        if name in nodes:
            per_run[run] += ms
    return statistics.median(per_run)


def stage_times(events: list[dict], stage_of_node: dict[str, str]) -> tuple[dict[str, float], float]:
    """Per-stage milliseconds of one profiled session from onnxruntime's trace ``events``: each node's kernel
    time summed per stage within each run, then the median over the runs. The first run is a warm-up (first
    allocations, kernel set-up) and does not count; with one run only, that run counts.

    The median, not the mean, because this machine has slow spells of seconds: one run caught in one would
    otherwise move every stage it touched by a third of its slowdown (at ``--repeat 3``).

    Returns:
        stage_ms: ``{stage: ms}`` over :data:`STAGE_NAMES`.
        unattributed_ms: the median time of the nodes :func:`stage_of_optimized_nodes` could not place.
    """
    timed = _timed_runs(events)
    per_run = [dict.fromkeys(STAGE_NAMES, 0.0) for _ in timed]
    unattributed = [0.0 for _ in timed]
    for run, name, ms in _kernel_events(events, timed):
        stage = stage_of_node.get(name)
        if stage is None:
            unattributed[run] += ms
        else:
            per_run[run][stage] += ms
    stage_ms = {stage: statistics.median(run[stage] for run in per_run) for stage in STAGE_NAMES}
    return stage_ms, statistics.median(unattributed)
