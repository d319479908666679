"""onnxruntime timings, end to end and per stage: the profiler's node times on an unsimplified copy of the graph,
each node attributed by its exporter stack trace to a row of :data:`tadp.core.stages.STAGES`.

Run it in a spawned process that does no torch compute: PyTorch's OpenMP threads keep spinning after a torch
op and slow onnxruntime down in the same process."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from tadp.core.stages import STAGE_NAMES, stage_of_stack
from tadp.runtime.session import create_session

from .timing import median_ms

__all__ = ["onnx_worker"]


def onnx_worker(production: str, profiling: str, clouds: dict, threads: int, repeat: int) -> dict:
    """Runs in a spawned process: end-to-end times of the production file, per-stage times of the profiled one."""
    import onnx

    session = create_session(production, threads)
    out = {"end_to_end_ms": {}, "stage_ms": {}}
    for name, points in clouds.items():
        out["end_to_end_ms"][name] = median_ms(lambda: session.run(None, {"points": points}), repeat)
    graph = onnx.load(profiling)
    stage_of_node = {}
    for node in graph.graph.node:
        stack = next((p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.stack_trace"), "")
        stage_of_node[node.name] = stage_of_stack(stack)
    for name, points in clouds.items():
        s = create_session(profiling, threads,
                           profile_prefix=os.path.join(tempfile.gettempdir(), f"tadp_profile_{os.getpid()}"))
        for _ in range(1 + repeat):
            s.run(None, {"points": points})
        profile = Path(s.end_profiling())
        events = json.loads(profile.read_text())
        profile.unlink()
        totals = dict.fromkeys(STAGE_NAMES, 0.0)
        for event in events:
            if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                node = event["name"][: -len("_kernel_time")]
                totals[stage_of_node.get(node, "decode")] += event["dur"] / 1e3
        out["stage_ms"][name] = {k: v / (1 + repeat) for k, v in totals.items()}
    return out
