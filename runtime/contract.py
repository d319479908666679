"""The ONNX file's contract: input and output names, element types and dynamic axes, checked before any number.

Shared by the exporter (which writes it), the parity check and the runtime (which refuse a file that breaks it).
"""

from __future__ import annotations

from dataclasses import dataclass

from tadp.core.stages import STAGE_OUTPUTS

__all__ = ["TensorSpec", "INPUTS", "OUTPUTS", "STAGE_OUTPUTS", "ContractError", "check_contract"]


@dataclass(frozen=True)
class TensorSpec:
    """``dims``: an int for a fixed size, a tuple of ints for a fixed size among those (what the model's config
    decides), a str for a named dynamic axis."""

    name: str
    dtype: str  # onnxruntime's type string, e.g. "tensor(float)"
    dims: tuple


# Point columns: x, y, z, reflectance and what an OpenPCDet config adds (a timestamp, an elongation).
INPUTS = (TensorSpec("points", "tensor(float)", ("num_points", tuple(range(4, 17)))),)
OUTPUTS = (
    # x, y, z, l, w, h, yaw, and vx, vy for a model that predicts velocity.
    TensorSpec("boxes", "tensor(float)", ("num_detections", (7, 9))),
    TensorSpec("scores", "tensor(float)", ("num_detections",)),
    TensorSpec("labels", "tensor(int64)", ("num_detections",)),
)


class ContractError(ValueError):
    """The file's inputs or outputs differ from the contract (names, element types, ranks, dynamic axes)."""


def _check(kind: str, actual, expected) -> None:
    names = [a.name for a in actual]
    wanted = [e.name for e in expected]
    if names[:len(wanted)] != wanted:
        raise ContractError(f"{kind} names {names} != {wanted}")
    for a, e in zip(actual, expected):
        if a.type != e.dtype:
            raise ContractError(f"{kind} {a.name!r}: element type {a.type}, expected {e.dtype}")
        if len(a.shape) != len(e.dims):
            raise ContractError(f"{kind} {a.name!r}: rank {len(a.shape)} (shape {a.shape}), expected {e.dims}")
        for axis, (got, want) in enumerate(zip(a.shape, e.dims)):
            if isinstance(want, int) and got != want:
                raise ContractError(f"{kind} {a.name!r}: axis {axis} is {got}, expected {want}")
            if isinstance(want, tuple) and got not in want:
                raise ContractError(f"{kind} {a.name!r}: axis {axis} is {got}, expected one of {list(want)}")
            if isinstance(want, str) and isinstance(got, int):
                raise ContractError(f"{kind} {a.name!r}: axis {axis} is fixed at {got}, expected dynamic ({want})")


def check_contract(session) -> None:
    """Raise :class:`ContractError` unless an ``onnxruntime.InferenceSession`` has the contract's interface."""
    inputs = session.get_inputs()
    if len(inputs) != len(INPUTS):
        raise ContractError(f"{len(inputs)} inputs {[i.name for i in inputs]}, expected {[i.name for i in INPUTS]}")
    _check("input", inputs, INPUTS)
    _check("output", session.get_outputs(), OUTPUTS)
