"""The one place an onnxruntime session is made (CPU provider, thread settings, memory arena)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["create_session"]


def create_session(model: str | Path | bytes, threads: int | None = None, *, profile_prefix: str | None = None,
                   optimized_path: str | None = None, memory_arena: bool = True):
    """An ``onnxruntime.InferenceSession`` on the CPU.

    ``threads``: intra-op threads (None: onnxruntime's default, one per core); inter-op parallelism stays at 1,
    since the graph is one chain. ``profile_prefix``: turn on onnxruntime's profiler, writing there.
    ``optimized_path``: also save the graph as onnxruntime optimised it (fused and re-laid-out nodes renamed).
    ``memory_arena``: onnxruntime's CPU arena keeps the largest working set it has seen and reuses it (fast for
    one cloud size); off, every run allocates and frees its own buffers, so a long-running service with mixed
    cloud sizes returns memory after each request."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    options.enable_cpu_mem_arena = memory_arena
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    if optimized_path is not None:
        options.optimized_model_filepath = optimized_path
        options.log_severity_level = 3  # its notice that the saved graph is machine-specific is what we want
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
