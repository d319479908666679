"""Weight-space interpolation of two checkpoints of one preset.

A model fine-tuned on a new data distribution (here, a new synthetic generator version) and the model it started
from lie in one basin, so ``(1 - weight) * first + weight * second`` is itself a working model; its accuracy
on data unlike both training sets is often above either end's (Wortsman et al., "Robust fine-tuning of zero-shot
models", CVPR 2022). ``tadp average-weights`` writes such a checkpoint in the training layout (weights,
optimizer moments, training record), so ``tadp train --resume`` continues from it and ``tadp export`` reads it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

__all__ = ["WeightAverageError", "interpolate_state", "average_checkpoints"]


class WeightAverageError(ValueError):
    """Two checkpoints that cannot be averaged: other presets, other keys, other shapes or dtypes."""


def interpolate_state(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor],
                      weight: float) -> dict[str, torch.Tensor]:
    """``(1 - weight) * first + weight * second`` for every floating tensor (weights and batch-norm running
    statistics), computed in float64 and stored in the tensor's own dtype. Integer tensors (batch-norm's
    ``num_batches_tracked``) are counters, not coordinates: they are taken from ``second``."""
    if not 0.0 <= weight <= 1.0:
        raise WeightAverageError(f"weight must lie in [0, 1], got {weight}")
    if set(first) != set(second):
        only = sorted(set(first) ^ set(second))
        raise WeightAverageError(f"the checkpoints hold different tensors: {only[:8]}{' ...' if len(only) > 8 else ''}")
    out = {}
    for key, a in first.items():
        b = second[key]
        if a.shape != b.shape or a.dtype != b.dtype:
            raise WeightAverageError(f"{key}: {tuple(a.shape)} {a.dtype} against {tuple(b.shape)} {b.dtype}")
        if a.is_floating_point():
            out[key] = (a.double() * (1.0 - weight) + b.double() * weight).to(a.dtype)
        else:
            out[key] = b.clone()
    return out


def _metadata(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return dict(f.metadata() or {})


def average_checkpoints(first: str | Path, second: str | Path, weight: float, out: str | Path) -> Path:
    """Write ``out`` (``.safetensors``): the interpolation of two ``.safetensors`` checkpoints of one preset.

    Beside it, as the training loop writes them: ``<stem>.optim.safetensors``, the second checkpoint's Adam
    moments (the later run's, which a resumed run continues), and ``<stem>.json``, the second checkpoint's
    training record with a ``weight_average`` entry naming both ends (path, step, SHA-256 of the file) and the
    weight. The operating threshold recorded in either end belongs to that end's scores: it is not carried over
    (choose it again with ``tadp export --choose-threshold-on``)."""
    from safetensors.torch import load_file, save_file

    first, second, out = Path(first), Path(second), Path(out)
    if out.resolve() in (first.resolve(), second.resolve()):
        raise WeightAverageError(f"{out} is one of the checkpoints averaged: write the average elsewhere")
    meta_a, meta_b = _metadata(first), _metadata(second)
    if meta_a.get("preset") != meta_b.get("preset"):
        raise WeightAverageError(f"{first} is preset {meta_a.get('preset')!r}, {second} is {meta_b.get('preset')!r}")
    state = interpolate_state(load_file(str(first)), load_file(str(second)), weight)
    metadata = {k: v for k, v in meta_b.items() if k in ("preset", "config")}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(out), metadata=metadata)
    optim = second.with_suffix(".optim.safetensors")
    if optim.exists():
        shutil.copyfile(optim, out.with_suffix(".optim.safetensors"))
    record_path = _record_path(second)
    record = json.loads(record_path.read_text()) if record_path is not None else {}
    # Paths change (a committed checkpoint is overwritten by its successor); the digests name the ends for good.
    record["weight_average"] = {"first": str(first), "second": str(second), "weight_of_second": weight,
                                "first_step": _step(first), "second_step": record.get("step"),
                                "first_sha256": _sha256(first), "second_sha256": _sha256(second)}
    out.with_suffix(".json").write_text(json.dumps(record, indent=2))
    return out


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _record_path(checkpoint: Path) -> Path | None:
    """The training record beside a checkpoint: ``<stem>.json`` in a run folder, ``<stem>.training.json`` where
    a checkpoint is committed (``checkpoints/``)."""
    for suffix in (".json", ".training.json"):
        path = checkpoint.with_suffix(suffix)
        if path.exists():
            return path
    return None


def _step(checkpoint: Path) -> int | None:
    record = _record_path(checkpoint)
    return json.loads(record.read_text()).get("step") if record is not None else None
