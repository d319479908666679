"""One spelling of a precision everywhere: ``f32``, ``bf16``, ``int8`` (training, export, the runtime, the CLI
and the service's settings). ``fp32``, the spelling training and export used before, is read as ``f32`` so old
files, checkpoints' records and scripts keep working."""

from __future__ import annotations

import sys

__all__ = ["canonical_precision", "OLD_SPELLINGS"]

OLD_SPELLINGS = {"fp32": "f32"}


def canonical_precision(value: str, warn: bool = False) -> str:
    """``value`` in the one spelling; with ``warn``, an old spelling says so on standard error, once per call."""
    new = OLD_SPELLINGS.get(value)
    if new is None:
        return value
    if warn:
        print(f"tadp: precision {value!r} is now spelled {new!r}; {value!r} still works", file=sys.stderr)
    return new
