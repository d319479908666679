"""Rewrites of the exported ONNX graph that change no value it computes, only what onnxruntime spends on it."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

__all__ = ["uniform_initializers_to_ops", "drop_index_casts"]

# Operators whose second input is an index tensor that ONNX allows to be int32 or int64.
_INT32_INDEX_OPS = {"Gather", "GatherElements", "ScatterElements"}


def uniform_initializers_to_ops(model: onnx.ModelProto, min_elements: int = 4096) -> int:
    """Replace large initializers holding one repeated value (the exporter folds ``torch.zeros(n)`` lookup grids
    into the file) by ``ConstantOfShape`` nodes. Returns how many were replaced."""
    keep, nodes = [], []
    for init in model.graph.initializer:
        if int(np.prod(init.dims)) >= min_elements:
            values = numpy_helper.to_array(init)
            if values.size and np.all(values == values.flat[0]):
                shape_name = f"{init.name}__shape"
                nodes.append(helper.make_node("Constant", [], [shape_name], value=numpy_helper.from_array(
                    np.array(values.shape, dtype=np.int64), shape_name)))
                nodes.append(helper.make_node("ConstantOfShape", [shape_name], [init.name],
                                              value=numpy_helper.from_array(values.flat[:1].copy(), "value")))
                continue
        keep.append(init)
    if nodes:
        del model.graph.initializer[:]
        model.graph.initializer.extend(keep)
        existing = list(model.graph.node)
        del model.graph.node[:]
        model.graph.node.extend(nodes + existing)
    return len(nodes) // 2


def _elem_types(model: onnx.ModelProto) -> dict[str, int]:
    inferred = onnx.shape_inference.infer_shapes(model, data_prop=False)
    graph = inferred.graph
    types = {v.name: v.type.tensor_type.elem_type for v in (*graph.value_info, *graph.input, *graph.output)}
    types.update({init.name: init.data_type for init in graph.initializer})
    return types


def drop_index_casts(model: onnx.ModelProto) -> int:
    """Remove the int32 -> int64 Casts that only feed the index input of a Gather, GatherElements or
    ScatterElements, which take int32 indices as they are. Returns how many were removed.

    torch indexes with int64 only, so the exporter casts every int32 index (the sparse index maps are int32:
    ``models.ops.sparse.index_maps``); onnxruntime would then spend a pass per lookup widening it, and read
    twice the bytes. A Cast is kept if anything else reads its output (or it is a graph output), so no other
    operator ever sees an int32 where it had an int64; the values are the same numbers either way."""
    types = _elem_types(model)
    graph = model.graph
    outputs = {o.name for o in graph.output}
    readers: dict[str, list[tuple[onnx.NodeProto, int]]] = {}
    for node in graph.node:
        for position, name in enumerate(node.input):
            readers.setdefault(name, []).append((node, position))
    dropped = []
    for node in graph.node:
        if node.op_type != "Cast" or types.get(node.input[0]) != TensorProto.INT32:
            continue
        to = next(a.i for a in node.attribute if a.name == "to")
        uses = readers.get(node.output[0], [])
        if to != TensorProto.INT64 or node.output[0] in outputs or not uses:
            continue
        if all(reader.op_type in _INT32_INDEX_OPS and position == 1 for reader, position in uses):
            for reader, position in uses:
                reader.input[position] = node.input[0]
            dropped.append(node)
    for node in dropped:
        graph.node.remove(node)
    return len(dropped)
