"""1-D integer tables read and written by index, in the form onnxruntime runs fastest.

Lookups are ``torch.gather`` (ONNX GatherElements), writes ``Tensor.scatter`` (ScatterElements), tables int32.
Measured in onnxruntime 1.32, 2 threads, 2M random lookups: GatherElements on an int32 table 3.3 ms, Gather
(``index_select``) 10.6 ms on int32 and 41.7 ms on int64; int32 Add / Mul run about 3.5x faster than int64. torch
indexes with int64 only, so these helpers widen the index with ``.long()``; the exporter drops those Casts again
(``tadp.export.graph_passes.drop_index_casts``), since ONNX's gathers and ScatterElements take int32 indices.
"""

from __future__ import annotations

import torch

__all__ = ["lookup", "scatter", "arange32", "sparse_nonzero", "NONZERO_BLOCK"]

NONZERO_BLOCK = 16  # entries per block of sparse_nonzero


def lookup(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a 1-D ``table``; the result has the shape of ``index``."""
    if index.dim() == 1:  # no Reshape pair in the graph: onnxruntime spends ~8 us on each, even when it is a no-op
        return table.gather(0, index.long())
    return table.gather(0, index.reshape(-1).long()).reshape(index.shape)


def scatter(table: torch.Tensor, index: torch.Tensor, values: torch.Tensor, reduce: str | None = None) -> torch.Tensor:
    """``table`` with ``table[index] = values`` (1-D; ``index`` and ``values`` of one shape). Without ``reduce``,
    indices must be unique except where they all write one value or land in a spare entry that is dropped (ONNX
    leaves the winner undefined); ``reduce="amin"`` keeps the smallest."""
    if index.dim() != 1 or values.dim() != 1:
        index, values = index.reshape(-1), values.reshape(-1)
    index = index.long()
    if reduce is None:
        return table.scatter(0, index, values)
    return table.scatter_reduce(0, index, values, reduce=reduce)


def arange32(start: int, count, device) -> torch.Tensor:
    """``start, start + 1, ..., start + count - 1`` as int32 (``count`` may be a traced size)."""
    return torch.arange(start, start + count, dtype=torch.int32, device=device)


def sparse_nonzero(flags: torch.Tensor, block: int = NONZERO_BLOCK) -> torch.Tensor:
    """Positions (int32, ascending) of the nonzero entries of a mostly-zero 1-D ``uint8`` vector whose length is
    a multiple of ``block``: ``torch.nonzero(flags).squeeze(1)``, in two stages.

    onnxruntime's NonZero runs one thread over every entry: 1.44 ms over a 566k-cell bird's-eye grid with 1.7 %
    of it set (KITTI's second level). Marking the blocks that hold a set entry (ReduceMax over ``[L / block,
    block]``), one NonZero over those marks and a second over the chosen blocks' entries take 0.49 ms there."""
    rows = flags.view(-1, block)
    chosen = torch.nonzero(rows.amax(dim=1)).squeeze(1).int()
    inner = torch.nonzero(rows.index_select(0, chosen.long()).reshape(-1)).squeeze(1).int()
    row = inner // block
    return lookup(chosen, row) * block + (inner - row * block)
