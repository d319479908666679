"""``tadp bench-train``: training throughput and loss agreement, f32 against bf16, on the same batches.

Both precisions start from the same initial weights and take the same augmented batches in the same order (each
batch seeded by its index), so the only difference between the two loss curves is the arithmetic. Agreement is
judged against the curves' own noise: the mean total loss over windows of steps, with its standard error.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["compare_precisions", "to_markdown"]


def _run(preset: str, data: str | Path, precision: str, steps: int, threads: int, seed: int,
         gt_sampling: int, database=None) -> dict:
    from tadp.models.build import build_model
    from tadp.models.training.dataset import KittiDataset
    from tadp.models.training.train import TrainConfig, dense_channels_last, training_sample, training_step

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    config = TrainConfig(precision=precision, seed=seed, threads=threads, gt_sampling_target=gt_sampling)
    dataset = KittiDataset(data)
    model = build_model(preset, seed=seed).train()
    if precision == "bf16":
        dense_channels_last(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    order = np.random.default_rng([seed, 0]).permutation(len(dataset))
    losses, seconds, frames = [], [], 0
    for step in range(steps):
        rng = np.random.default_rng([seed, 0, step])
        batch = order[(step * config.batch_size) % len(order):][:config.batch_size]
        samples = [training_sample(dataset[int(i)], database, config, rng) for i in batch]
        started = time.perf_counter()
        terms = training_step(model, optimizer, samples, config)
        seconds.append(time.perf_counter() - started)
        losses.append({k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in terms.items()})
        frames += len(samples)
    timed = seconds[1:] if len(seconds) > 1 else seconds  # the first step pays one-time allocations
    return {"precision": precision, "steps": steps, "losses": losses, "step_seconds": seconds,
            "frames_per_second": config.batch_size / float(np.median(timed))}


def compare_precisions(preset: str, data: str | Path, steps: int = 200, threads: int = 1, seed: int = 0,
                       gt_sampling: int = 15, window: int = 50, precisions=("f32", "bf16")) -> dict:
    """Train ``steps`` steps per precision from the same start; throughput and windowed loss means."""
    from tadp.models.training.dataset import KittiDataset
    from tadp.models.training.sensor_augment import ObjectDatabase
    from tadp.models.training.train import native_bf16, resolve_precision

    database = ObjectDatabase.from_dataset(KittiDataset(data)) if gt_sampling else None
    runs = {p: _run(preset, data, p, steps, threads, seed, gt_sampling, copy.deepcopy(database))
            for p in precisions}
    windows = []
    for start in range(0, steps, window):
        row = {"steps": f"{start + 1}-{min(start + window, steps)}"}
        for p, run in runs.items():
            total = np.array([step["total"] for step in run["losses"][start:start + window]])
            row[p] = (float(total.mean()), float(total.std(ddof=1) / np.sqrt(len(total))) if len(total) > 1
                      else 0.0)
        windows.append(row)
    return {"preset": preset, "data": str(data), "threads": threads, "steps": steps, "window": window,
            "native_bf16": native_bf16(), "auto_precision": resolve_precision("auto"),
            "frames_per_second": {p: r["frames_per_second"] for p, r in runs.items()},
            "median_step_seconds": {p: float(np.median(r["step_seconds"][1:] or r["step_seconds"]))
                                    for p, r in runs.items()},
            "windows": windows, "runs": runs}


def to_markdown(report: dict) -> str:
    precisions = list(report["frames_per_second"])
    lines = [f"Preset `{report['preset']}`, {report['threads']} thread(s), batch 4, {report['steps']} steps per "
             f"precision from the same initial weights on the same batches. This CPU "
             f"{'has' if report['native_bf16'] else 'has no'} native bf16: `--precision auto` trains in "
             f"{report['auto_precision']}.", "",
             "| precision | step s (median) | frames/s |", "|---|---|---|"]
    for p in precisions:
        lines.append(f"| {p} | {report['median_step_seconds'][p]:.2f} | {report['frames_per_second'][p]:.2f} |")
    lines += ["", "| steps | " + " | ".join(f"{p} total loss (mean ± s.e.)" for p in precisions) + " |",
              "|---|" + "---|" * len(precisions)]
    for row in report["windows"]:
        lines.append(f"| {row['steps']} | " + " | ".join(f"{row[p][0]:.3f} ± {row[p][1]:.3f}" for p in precisions)
                     + " |")
    return "\n".join(lines)
