"""Rewrites of the exported ONNX graph that change what onnxruntime spends on it, not what it computes: each
gives the same values, or (:func:`fold_scales_into_matmul_weights`) the same up to float rounding."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

__all__ = ["uniform_initializers_to_ops", "drop_index_casts", "squeeze_nonzero_directly",
           "fold_constant_reshapes", "fold_scales_into_matmul_weights", "matmul_bias_to_gemm"]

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


def _constant_values(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    values = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    return values


def _readers_and_producers(graph: onnx.GraphProto) -> tuple[dict[str, list[onnx.NodeProto]],
                                                             dict[str, onnx.NodeProto]]:
    """The nodes that read each tensor, and the node that writes it."""
    readers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    return readers, {name: node for node in graph.node for name in node.output}


def squeeze_nonzero_directly(model: onnx.ModelProto) -> int:
    """Rewrite ``NonZero -> Transpose(perm=[1, 0]) -> Squeeze(axes=[1])``, the exporter's form of
    ``torch.nonzero(x).squeeze(1)`` for a 1-D ``x``, as ``NonZero -> Squeeze(axes=[0])``. Returns how many
    Transposes were removed.

    ONNX's NonZero gives ``[rank, n]`` and torch's ``[n, rank]``, so the exporter transposes, and for a 1-D input
    that Transpose moves the ``n`` int64 positions only for the axis to be dropped again: 30-60 us each in
    onnxruntime's profile, 12 of them in the paper preset's index maps. A Squeeze of axis 1 only succeeds where that axis
    has size 1, so the pattern itself says the input was 1-D. ``Shape`` readers of the transposed ``[n, 1]`` that
    take its first entry (``start=0, end=1``, the exporter's ``size(0)``) read ``Shape(start=1, end=2)`` of the
    NonZero output instead; a Transpose with any other reader is kept."""
    graph = model.graph
    constants = _constant_values(model)
    outputs = {o.name for o in graph.output}
    readers, producer = _readers_and_producers(graph)

    def attribute(node, name, default=None):
        return next((helper.get_attribute_value(a) for a in node.attribute if a.name == name), default)

    def squeezes_axis_one(node) -> bool:
        return (node.op_type == "Squeeze" and len(node.input) == 2 and node.input[1] in constants
                and [int(a) for a in np.ravel(constants[node.input[1]])] == [1])

    def takes_first_dim(node) -> bool:
        return node.op_type == "Shape" and attribute(node, "start", 0) == 0 and attribute(node, "end") == 1

    axis_zero = "squeeze_nonzero_directly__axis0"
    removed = []
    for node in graph.node:
        source = producer.get(node.input[0]) if node.op_type == "Transpose" else None
        if source is None or source.op_type != "NonZero" or list(attribute(node, "perm", [])) != [1, 0]:
            continue
        uses = readers.get(node.output[0], [])
        if node.output[0] in outputs or not uses or not all(squeezes_axis_one(u) or takes_first_dim(u) for u in uses):
            continue
        if not any(squeezes_axis_one(u) for u in uses):
            continue
        for use in uses:
            use.input[0] = source.output[0]
            if use.op_type == "Squeeze":
                use.input[1] = axis_zero
            else:
                kept = [a for a in use.attribute if a.name not in ("start", "end")]
                del use.attribute[:]
                use.attribute.extend([*kept, helper.make_attribute("start", 1), helper.make_attribute("end", 2)])
        removed.append(node)
    for node in removed:
        graph.node.remove(node)
    if removed and axis_zero not in constants:
        graph.initializer.append(numpy_helper.from_array(np.array([0], dtype=np.int64), axis_zero))
    return len(removed)


def _reshaped(values: np.ndarray, shape: np.ndarray, allowzero: int) -> np.ndarray:
    """``values`` reshaped as ONNX's Reshape does: a 0 copies the input's dimension unless ``allowzero``."""
    target = [int(d) for d in shape]
    if not allowzero:
        target = [values.shape[i] if d == 0 else d for i, d in enumerate(target)]
    return values.reshape(target)


def fold_constant_reshapes(model: onnx.ModelProto) -> int:
    """Replace every Reshape of a constant by a constant shape with its result, an initializer. Returns how many
    were replaced.

    The exporter's own constant folding stops at 8,192 input elements, so the unsimplified graph computes every
    larger sparse-conv kernel (``weight.permute(...).reshape(K * Cin, Cout)``: 27,648 elements at 32 channels)
    on every run; onnxsim folds it in the shipped file. With a computed kernel the scale fold cannot apply and
    onnxruntime runs MatMul, Mul and Add where the shipped file runs one FusedGemm: the benchmark, which
    profiles the unsimplified copy, would time and name other nodes than the file it ships. Run before
    :func:`fold_scales_into_matmul_weights`, which needs the kernel as a constant."""
    graph = model.graph
    initializers = {init.name: init for init in graph.initializer}
    constants = _constant_values(model)
    outputs = {o.name for o in graph.output}
    folded = []
    for node in graph.node:
        if (node.op_type != "Reshape" or node.input[0] not in initializers or node.input[1] not in constants
                or node.output[0] in outputs):
            continue
        allowzero = next((a.i for a in node.attribute if a.name == "allowzero"), 0)
        values = _reshaped(numpy_helper.to_array(initializers[node.input[0]]), constants[node.input[1]], allowzero)
        graph.initializer.append(numpy_helper.from_array(values, node.output[0]))
        folded.append(node)
    for node in folded:
        graph.node.remove(node)
    sources = {name for node in folded for name in node.input}
    used = {name for node in graph.node for name in node.input} | outputs
    for init in [init for init in graph.initializer if init.name in sources and init.name not in used]:
        graph.initializer.remove(init)
    return len(folded)


def _column_constant_after_matmul(node, producer: dict, readers: dict, initializers: dict,
                                  outputs: set) -> tuple[onnx.NodeProto, np.ndarray, onnx.TensorProto] | None:
    """Where the two-input ``node`` combines ``MatMul(x, W)`` with a per-column constant ``c``, ``W [K, C]`` and
    ``c [C]`` or ``[1, C]`` both float32 initializers, and nothing else reads the product (nor is it an output):
    ``(the MatMul, W as an array, c's initializer)``; otherwise None."""
    for position in (0, 1):
        matmul = producer.get(node.input[position])
        constant = initializers.get(node.input[1 - position])
        if matmul is None or matmul.op_type != "MatMul" or constant is None or matmul.input[1] not in initializers:
            continue
        weight, values = numpy_helper.to_array(initializers[matmul.input[1]]), numpy_helper.to_array(constant)
        if (weight.ndim != 2 or weight.dtype != np.float32 or values.dtype != np.float32
                or values.shape not in ((weight.shape[1],), (1, weight.shape[1]))):
            continue
        if matmul.output[0] in outputs or len(readers.get(matmul.output[0], [])) != 1:
            continue
        return matmul, weight, constant
    return None


def _drop_initializers_unread(graph: onnx.GraphProto, names: set[str]) -> None:
    """Remove the initializers of ``names`` that no node reads any more."""
    used = {name for node in graph.node for name in node.input}
    for init in [init for init in graph.initializer if init.name in names and init.name not in used]:
        graph.initializer.remove(init)


def fold_scales_into_matmul_weights(model: onnx.ModelProto) -> int:
    """Rewrite ``Mul(MatMul(x, W), s)``, with ``W [K, C]`` and ``s [C]`` (or ``[1, C]``) both constant, as
    ``MatMul(x, W * s)``. Returns how many Muls were removed.

    Every sparse convolution's GEMM is followed by its BatchNorm's scale and shift (``batch_norm_rows``), and
    onnxruntime fuses neither into a MatMul: the Mul is one more pass over the ``[M, C]`` output (2 ms per frame
    in the shipped preset's sparse backbone). ``(x @ W) * s`` and ``x @ (W * s)`` differ by float rounding only.
    A MatMul whose output anything else reads is left alone; a weight that other nodes read too is copied, not
    changed."""
    graph = model.graph
    initializers = {init.name: init for init in graph.initializer}
    outputs = {o.name for o in graph.output}
    readers, producer = _readers_and_producers(graph)
    removed, replaced = [], set()
    for node in graph.node:
        found = _column_constant_after_matmul(node, producer, readers, initializers, outputs) \
            if node.op_type == "Mul" else None
        if found is None:
            continue
        matmul, weight, scale = found
        name = f"{matmul.input[1]}__scaled_by_{scale.name}"
        graph.initializer.append(numpy_helper.from_array(weight * numpy_helper.to_array(scale).reshape(-1), name))
        replaced.update((matmul.input[1], scale.name))
        matmul.input[1] = name
        matmul.output[0] = node.output[0]
        removed.append(node)
    for node in removed:
        graph.node.remove(node)
    _drop_initializers_unread(graph, replaced)
    return len(removed)


def matmul_bias_to_gemm(model: onnx.ModelProto) -> int:
    """Rewrite ``Add(MatMul(x, W), b)``, with ``x`` of rank 2, ``W [K, C]`` and ``b [C]`` (or ``[1, C]``) both
    constant, as ``Gemm(x, W, b)``. Returns how many pairs were rewritten.

    The same sum in one operator. It matters to the int8 file: quantized, a MatMul and its bias Add are a
    ``QLinearMatMul`` that rounds the product to uint8 and a ``QLinearAdd`` that adds the bias and rounds again,
    broadcast over a short row (0.9 ms for 27k x 8 on the shipped preset's first level); a Gemm takes the bias in
    int32 inside the product (onnxruntime's ``QGemm``), one rounding and no second pass. Float32 onnxruntime fuses
    the pair into a Gemm already. A MatMul whose output anything else reads is left alone."""
    graph = model.graph
    initializers = {init.name: init for init in graph.initializer}
    outputs = {o.name for o in graph.output}
    readers, producer = _readers_and_producers(graph)
    inferred = onnx.shape_inference.infer_shapes(model, data_prop=True).graph
    rank = {v.name: len(v.type.tensor_type.shape.dim) for v in (*inferred.value_info, *inferred.input)
            if v.type.tensor_type.HasField("shape")}
    rewritten, reshaped = 0, set()
    for node in list(graph.node):
        found = _column_constant_after_matmul(node, producer, readers, initializers, outputs) \
            if node.op_type == "Add" else None
        if found is None or rank.get(found[0].input[0]) != 2:
            continue
        matmul, _, bias = found
        name = bias.name
        if len(bias.dims) != 1:
            name = f"{bias.name}__as_vector"
            if name not in initializers:
                initializers[name] = numpy_helper.from_array(numpy_helper.to_array(bias).reshape(-1), name)
                graph.initializer.append(initializers[name])
                reshaped.add(bias.name)
        gemm = helper.make_node("Gemm", [matmul.input[0], matmul.input[1], name], [node.output[0]],
                                name=matmul.name)  # the float32 file's name, which metadata quotes
        index = list(graph.node).index(matmul)
        graph.node.remove(matmul)
        graph.node.remove(node)
        graph.node.insert(index, gemm)
        rewritten += 1
    _drop_initializers_unread(graph, reshaped)
    return rewritten
