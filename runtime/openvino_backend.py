"""The same ``tadp export`` file on OpenVINO, the second CPU runtime (optional extra: ``pip install tadp[openvino]``).

OpenVINO reads the standard-operator file unchanged (NonZero, ScatterND, GridSample, TopK and, for an int8 file,
QuantizeLinear / DequantizeLinear). ``precision`` is its inference precision for the floating-point arithmetic:
``f32``, or ``bf16`` on the CPU's AMX / AVX-512 bf16 units. On those CPUs OpenVINO's default is bf16, so f32 is
always asked for explicitly. On a CPU without them OpenVINO would compile a bf16 request in f32 without a word,
so bf16 is refused there (:func:`openvino_bf16_supported`). An int8 file's quantized operators run in int8 under
either. Under bf16 the voxelizer's arithmetic is kept in f32 (:func:`voxelizer_kept_f32`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadp.core.points import as_points
from tadp.core.precision import canonical_precision

from .contract import check_contract
from .metadata import ModelMetadata

__all__ = ["OpenVinoBackend", "OpenVinoCompileError", "OPENVINO_PRECISIONS", "openvino_available",
           "openvino_bf16_supported", "cpu_capabilities", "CompiledFile",
           "compile_for_cpu", "run_all", "read_metadata_props", "lookups_as_gather", "voxelizer_kept_f32"]

OPENVINO_PRECISIONS = ("f32", "bf16")
_ELEMENT_TYPES = {"f32": "tensor(float)", "i64": "tensor(int64)", "i32": "tensor(int32)", "f16": "tensor(float16)",
                  "bf16": "tensor(bfloat16)", "u8": "tensor(uint8)", "i8": "tensor(int8)"}


def openvino_available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def cpu_capabilities() -> list[str]:
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of this CPU (``FP32``, ``INT8``, ``BF16`` where it has AMX or
    AVX-512 BF16, ...)."""
    import openvino as ov

    return [str(c) for c in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")]


def openvino_bf16_supported() -> bool:
    """Whether OpenVINO runs bf16 on this CPU. Where it does not (an AVX2 AMD EPYC: ``FP32, INT8, BIN,
    EXPORT_IMPORT``), ``INFERENCE_PRECISION_HINT=bf16`` compiles every operator in f32 and raises nothing."""
    return openvino_available() and "BF16" in cpu_capabilities()


@dataclass(frozen=True)
class _Port:
    """An OpenVINO port seen as the contract sees an onnxruntime NodeArg (name, type string, shape)."""

    name: str
    type: str
    shape: list


def _port(port) -> _Port:
    shape = [d.get_length() if d.is_static else "dynamic" for d in port.get_partial_shape()]
    element = port.get_element_type().get_type_name()
    return _Port(port.get_any_name(), _ELEMENT_TYPES.get(element, element), shape)


class _Interface:
    def __init__(self, model):
        self._inputs = [_port(p) for p in model.inputs]
        self._outputs = [_port(p) for p in model.outputs]

    def get_inputs(self):
        return self._inputs

    def get_outputs(self):
        return self._outputs


def read_metadata_props(path: Path) -> dict[str, str]:
    """The file's ``metadata_props`` (OpenVINO does not expose them), read without the weights' payload."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def lookups_as_gather(model) -> int:
    """Rewrites, in OpenVINO's in-memory ``model``, every GatherElements whose data and indices are 1-D (the
    integer table lookups of the voxelizer and the index maps, ``tadp.models.ops.lookup``) as a Gather on axis 0,
    the same operation for 1-D inputs; returns how many. The file is not changed.

    The file writes them as GatherElements because onnxruntime runs that about 3x faster than Gather on int32
    tables; OpenVINO's CPU plugin is the other way round: GatherElements runs in a reference kernel, Gather of
    scalars in a vectorised one (shipped preset, KITTI 000002, 1 thread, f32: the lookups took 15.3 ms as
    GatherElements, 4.6 ms as Gather)."""
    import openvino.opset8 as ops

    replaced = 0
    for node in model.get_ordered_ops():
        if node.get_type_name() != "GatherElements":
            continue
        data, index = node.input_value(0), node.input_value(1)
        if not all(port.get_partial_shape().rank.is_static and port.get_partial_shape().rank.get_length() == 1
                   for port in (data, index)):
            continue
        gather = ops.gather(data, index, ops.constant(np.int64(0)))
        gather.set_friendly_name(node.get_friendly_name())
        node.output(0).replace(gather.output(0))
        replaced += 1
    return replaced


# The operators OpenVINO's bf16 mode treats as the network's arithmetic (its CPU plugin's list, restricted to the
# ones a tadp graph has): lowered to bf16 wherever they are, and the boundary of the graph's f32 tail.
_MATRIX_OPS = frozenset({"Convolution", "GroupConvolution", "ConvolutionBackpropData", "MatMul", "Interpolate"})
# Operators that only move or reshape data: a value keeps its precision through them.
_DATA_MOVEMENT = frozenset({"Reshape", "Squeeze", "Unsqueeze", "Gather", "Transpose"})


def voxelizer_kept_f32(model) -> list[str]:
    """Makes the float results of the graph's head (everything computed from the points before the first matrix
    operator: the voxelizer) extra outputs of OpenVINO's in-memory ``model``; returns their names. The file is not
    changed and :func:`run_all` returns only the file's outputs.

    Why: under ``INFERENCE_PRECISION_HINT=bf16`` OpenVINO lowers every float operator to bf16 except the graph's
    tail, the operators between the last matrix operator and an output. The voxelizer is at the other end: in bf16
    its range checks, voxel coordinates and per-voxel means carry 8 significant bits (0.25 m steps at 40 m), so
    points change voxels and the first convolution sees shifted coordinates. An output makes them tail. Measured
    on the shipped preset, 200 synthetic validation frames: Car 3D AP40 @0.7 moderate 94.78 -> 97.69 (f32: 97.69),
    f32 boxes matched 96.6 % -> 100 %; time per frame unchanged within noise (KITTI 000008, 2 threads: 46.5 / 47.4 ms).

    From each float tensor where the head meets the rest of the graph, the walk goes up through data-movement
    operators (reshape, gather) to the tensor that computed it: the voxel features, not their gathered
    ``[N, 27 * C]`` copies, become the output (a copy per inference of a few hundred kilobytes)."""
    import openvino as ov

    downstream: set[str] = set()  # reached through a matrix operator
    from_points: set[str] = set()  # computed from a Parameter (not constant-only)
    for node in model.get_ordered_ops():
        name = node.get_friendly_name()
        parents = [node.input_value(i).get_node() for i in range(node.get_input_size())]
        if node.get_type_name() in _MATRIX_OPS or any(p.get_friendly_name() in downstream for p in parents):
            downstream.add(name)
        if node.get_type_name() == "Parameter" or any(p.get_friendly_name() in from_points for p in parents):
            from_points.add(name)
    kept: dict[str, object] = {}
    for node in model.get_ordered_ops():
        name = node.get_friendly_name()
        if name in downstream or name not in from_points or node.get_type_name() == "Parameter":
            continue
        for output in node.outputs():
            if output.get_element_type() != ov.Type.f32 or not any(
                    target.get_node().get_friendly_name() in downstream for target in output.get_target_inputs()):
                continue
            source = output
            while (source.get_node().get_type_name() in _DATA_MOVEMENT
                   and source.get_node().input_value(0).get_node().get_friendly_name() in from_points):
                source = source.get_node().input_value(0)
            if source.get_node().get_type_name() != "Parameter":
                kept[f"{source.get_node().get_friendly_name()}:{source.get_index()}"] = source
    model.add_outputs(list(kept.values()))
    return list(kept)


class OpenVinoCompileError(ValueError):
    """OpenVINO read the file but its CPU plugin could not compile it at the asked precision on this CPU.

    Seen with ``--int8-scope all`` files under bf16 on an Intel Xeon with AMX (OpenVINO 2026.4): "No suitable
    implementations" for some int8 convolutions, while the same file compiles in f32 and the default (sparse)
    int8 scope compiles in both. Also raised for bf16 on a CPU without bf16 units, where OpenVINO would run f32
    under the name bf16."""


@dataclass(frozen=True)
class CompiledFile:
    """An OpenVINO ``CompiledModel`` of a tadp file; its first ``file_outputs`` outputs are the file's, in the
    file's order (any further ones were added by :func:`voxelizer_kept_f32`)."""

    compiled: object
    file_outputs: int


def compile_for_cpu(path: str | Path, threads: int | None = None, precision: str = "f32",
                    profile: bool = False) -> CompiledFile:
    """The ONNX file compiled by OpenVINO for the CPU, its contract checked first. ``profile``: per-node timings
    (OpenVINO's ``PERF_COUNT``, read from a request's ``profiling_info``; :mod:`tadp.bench.openvino_profile`)."""
    if precision not in OPENVINO_PRECISIONS:
        raise ValueError(f"OpenVINO precision must be one of {OPENVINO_PRECISIONS}, got {precision!r}")
    try:
        import openvino as ov
    except ImportError as error:
        raise ImportError("runtime 'openvino' needs OpenVINO: pip install 'tadp[openvino]'") from error
    core = ov.Core()
    model = core.read_model(str(path))
    check_contract(_Interface(model))
    file_outputs = len(model.outputs)
    lookups_as_gather(model)
    if precision == "bf16":
        capabilities = cpu_capabilities()
        if "BF16" not in capabilities:
            raise OpenVinoCompileError(
                f"OpenVINO cannot run {Path(path).name} at precision bf16 on this CPU: it has no bf16 units (AMX "
                f"or AVX-512 BF16; OpenVINO's CPU capabilities here: {', '.join(capabilities)}), so OpenVINO "
                f"would compute in f32 under the name bf16. Use precision 'f32'.")
        voxelizer_kept_f32(model)
    config = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    if profile:
        config["PERF_COUNT"] = True
    try:
        compiled = core.compile_model(model, "CPU", config)
    except RuntimeError as error:
        reason = (str(error).strip().splitlines()[-1].strip().rstrip(".") if str(error).strip()
                  else type(error).__name__)
        file_precision = canonical_precision(read_metadata_props(Path(path)).get("tadp.precision", "f32"))
        hint = (" Use precision 'f32': the file's int8 operators run in int8 at either precision."
                if file_precision == "int8" and precision == "bf16" else "")
        raise OpenVinoCompileError(f"OpenVINO cannot compile {Path(path).name} ({file_precision} file) at "
                                   f"precision {precision} on this CPU: {reason}.{hint}") from error
    return CompiledFile(compiled, file_outputs)


def run_all(compiled: CompiledFile, points: np.ndarray) -> list[np.ndarray]:
    """Every output of the file for one cloud, in the file's order."""
    request = compiled.compiled.create_infer_request()  # one per call: requests are not shared across threads
    columns = compiled.compiled.input(0).get_partial_shape()[1].get_length()  # the model's point columns (static)
    outputs = request.infer({"points": as_points(points, columns)}).to_tuple()
    return [np.asarray(t) for t in outputs[:compiled.file_outputs]]


class OpenVinoBackend:
    """A ``tadp export`` file compiled by OpenVINO for the CPU, its contract checked and its metadata read.

    Args:
        path: the ONNX file. threads: inference threads (None: OpenVINO's default).
        precision: ``f32`` or ``bf16`` (the floating-point arithmetic; see the module docstring).
    Raises:
        ImportError: OpenVINO is not installed (``pip install 'tadp[openvino]'``).
        ContractError, ValueError: as :class:`~tadp.runtime.onnx_backend.OnnxBackend`; ValueError also for a
            precision OpenVINO lacks. OpenVinoCompileError (a ValueError): the CPU plugin cannot compile the
            file at that precision on this CPU.
    """

    name = "openvino"

    def __init__(self, path: str | Path, threads: int | None = None, precision: str = "f32"):
        self.path = Path(path)
        self.compiled = compile_for_cpu(self.path, threads, precision)
        self.sha256 = hashlib.sha256(self.path.read_bytes()).hexdigest()
        self.precision = precision
        self.metadata = ModelMetadata.from_props(read_metadata_props(self.path))
        self.post = self.metadata.post
        self.weights = self.metadata.weights
        self.columns = self.metadata.columns
        self.point_columns = self.metadata.point_columns

    def raw(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph's outputs before NMS: boxes ``[M, 7]``, scores ``[M]``, labels ``[M]`` (int64)."""
        boxes, scores, labels = run_all(self.compiled, points)[:3]  # the contract's first three outputs
        return boxes.astype(np.float32, copy=False), scores.astype(np.float32, copy=False), labels.astype(np.int64)
