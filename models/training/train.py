"""The training loop: ``tadp train --preset NAME --data DIR``."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from tadp.core.geometry import iou_3d_pairs

from ..box_coder import decode_boxes, encode_boxes
from ..build import build_model
from ..detector import SingleStageDetector
from ..heads import HeadMaps
from .dataset import KittiDataset, Sample, augment
from .giou import giou_loss
from .losses import LossWeights, focal_loss, iou_loss, sine_difference, smooth_l1
from .object_bank import ObjectBank, PasteConfig
from .sensor_augment import ObjectDatabase, SensorNoise, object_dropout, sensor_noise
from .synth import ELEVATIONS
from .targets import assign_targets, direction_targets

__all__ = ["TrainConfig", "PRECISIONS", "compute_losses", "train", "save_checkpoint", "load_training_state",
           "training_step", "training_sample", "RealScans", "dense_channels_last", "native_bf16", "resolve_precision"]

PRECISIONS = ("f32", "bf16")


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX tiles or AVX-512 BF16).

    Without either, oneDNN emulates bf16 and autocast is a slowdown, not a speed-up: on an AVX2 AMD EPYC a
    ``tadp_lite_kitti_car`` step took 12.2 s in bf16 against 2.4 s in f32 (2 threads, ``tadp bench-train``)."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def resolve_precision(precision: str) -> str:
    """``"auto"`` -> ``"bf16"`` where the CPU has native bf16 (:func:`native_bf16`), else ``"f32"``; a named
    precision is returned as it is, after a check (``"fp32"``, the old spelling, is ``"f32"``)."""
    from tadp.core.precision import canonical_precision

    precision = canonical_precision(precision)
    if precision == "auto":
        return "bf16" if native_bf16() else "f32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be 'auto' or one of {PRECISIONS}, got {precision!r}")
    return precision


@dataclass
class TrainConfig:
    """The schedule of the paper by default: Adam, lr 0.003 decayed by 0.4 every 10 epochs, batch 4, 60 epochs."""

    epochs: int = 60
    batch_size: int = 4
    lr: float = 0.003
    lr_decay: float = 0.4
    lr_decay_every: int = 10
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 1
    max_minutes: float | None = None  # stop (and save) when this run's wall-clock budget is spent
    max_steps: int | None = None  # stop (and save) once the run, resumed parts included, has taken this many
    val_frames: int = 0  # frames held out from the end of the data for the per-epoch validation AP
    weights: LossWeights = field(default_factory=LossWeights)
    # Eq. 4's GIoU loss on the decoded boxes of positive anchors (the paper's best row, TADH with GIoU).
    giou: bool = True
    # bf16: the forward under bfloat16 autocast (AMX), the dense 2-D part channels-last; master weights, the
    # head's final maps, the losses and the optimizer stay float32. "auto" (the default) is resolved when the
    # config is made, to bf16 on CPUs with native bf16 and f32 elsewhere, so the log records what ran.
    precision: str = "auto"
    # Ground-truth sampling: paste objects from other training frames until a frame holds this many (0: off).
    gt_sampling_target: int = 15
    noise: SensorNoise = field(default_factory=SensorNoise)
    # Real scans (a KITTI-format folder, its frames ``real_frames`` or all): the objects of those frames pasted
    # into every training frame as ``bank`` says (``object_bank``), and, with chance ``real_share`` per sample,
    # one of those frames as the background in place of the synthetic one (its own cars kept as labels).
    real_data: str | None = None
    real_frames: tuple[str, ...] | None = None
    real_share: float = 0.0
    bank: PasteConfig = field(default_factory=lambda: PasteConfig(cars=0, negatives=0))
    # Weights to start from (a .safetensors checkpoint); the optimizer and the schedule start afresh.
    init: str | None = None

    def __post_init__(self):
        self.precision = resolve_precision(self.precision)


def _per_anchor(t: torch.Tensor, count: int, k: int) -> torch.Tensor:
    """``[A * k, H, W]`` -> ``[H * W * A, k]`` (the anchors' order)."""
    return t.permute(1, 2, 0).reshape(count, k)


def compute_losses(model: SingleStageDetector, maps: HeadMaps, samples: list[Sample], weights: LossWeights,
                   giou: bool = True) -> dict:
    """The loss terms over a batch, each normalised by the number of positive anchors.

    ``total = lambda * cls + mu * (iou + giou) + omega * box + delta * dir`` (Eq. 4). Our reading of Eq. 4: the
    paper gives ``L_giou = SmoothL1(1 - GIoU)`` beside the IoU-branch loss and no weight of its own, so it
    shares mu with the IoU term; it is computed on the decoded boxes of positive anchors against their ground
    truth, with gradients into the box branch."""
    anchors = model.anchors
    anchors_np = anchors.numpy().astype(np.float64)
    count = anchors.shape[0]
    num_classes = model.num_classes
    bins = model.config.post.num_dir_bins
    first = model.config.anchors[0]
    terms = {"cls": 0.0, "box": 0.0, "dir": 0.0, "iou": 0.0, "giou": 0.0}
    positives = 0
    for b, sample in enumerate(samples):
        targets = assign_targets(anchors_np, sample.gt_boxes, sample.gt_labels, sample.ignore_boxes,
                                 first.matched_threshold, first.unmatched_threshold)
        labels = torch.from_numpy(targets.labels)
        probs = _per_anchor(maps.cls_probs[b], count, num_classes)
        one_hot = torch.zeros(count, num_classes)
        pos = labels >= 0
        one_hot[pos, labels[pos]] = 1.0
        terms["cls"] = terms["cls"] + focal_loss(probs, one_hot, (labels != -2).float())
        index = torch.from_numpy(np.nonzero(targets.positive)[0])
        positives += len(index)
        if len(index) == 0:
            continue
        gt = torch.from_numpy(sample.gt_boxes[targets.matched[targets.positive]]).float()
        pos_anchors = anchors[index]
        pred = _per_anchor(maps.box[b], count, 7)[index]
        target = encode_boxes(gt, pos_anchors)
        pred_s, target_s = sine_difference(pred, target)
        terms["box"] = terms["box"] + smooth_l1(pred_s - target_s).sum()
        dir_target = torch.from_numpy(direction_targets(gt[:, 6].numpy(), bins, model.config.post.dir_offset))
        dir_logits = _per_anchor(maps.dir[b], count, bins)[index]
        terms["dir"] = terms["dir"] + torch.nn.functional.cross_entropy(dir_logits, dir_target, reduction="sum")
        if giou:
            terms["giou"] = terms["giou"] + giou_loss(decode_boxes(pred, pos_anchors), gt, smooth_l1)
        if maps.iou is not None:
            decoded = decode_boxes(pred.detach(), pos_anchors).numpy()
            target_iou = torch.from_numpy(iou_3d_pairs(decoded, gt.numpy())).float()
            terms["iou"] = terms["iou"] + iou_loss(_per_anchor(maps.iou[b], count, 1)[index, 0], target_iou)
    norm = max(positives, 1)
    out = {k: (v / norm if torch.is_tensor(v) else torch.tensor(0.0)) for k, v in terms.items()}
    out["total"] = (weights.cls * out["cls"] + weights.box * out["box"] + weights.dir * out["dir"]
                    + weights.iou * (out["iou"] + out["giou"]))
    out["positives"] = positives
    return out


def save_checkpoint(path: Path, model: SingleStageDetector, optimizer: torch.optim.Optimizer | None,
                    state: dict) -> None:
    """Weights as ``<path>`` (safetensors, no pickle); optimizer moments beside it as
    ``<stem>.optim.safetensors``; the rest (epoch, step, config, schedule) as ``<stem>.json``."""
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path),
              metadata={"preset": model.config.name, "config": model.config.to_json()})
    if optimizer is not None:
        tensors, meta = {}, {}
        for pid, st in optimizer.state_dict()["state"].items():
            for key, value in st.items():
                if torch.is_tensor(value):
                    tensors[f"{pid}.{key}"] = value.contiguous()
                else:
                    meta[f"{pid}.{key}"] = value
        save_file(tensors, str(path.with_suffix(".optim.safetensors")),
                  metadata={"scalars": json.dumps(meta), "param_groups": json.dumps(
                      optimizer.state_dict()["param_groups"])})
    path.with_suffix(".json").write_text(json.dumps(state, indent=2))


def load_training_state(path: Path, model: SingleStageDetector, optimizer: torch.optim.Optimizer) -> dict:
    from safetensors.torch import load_file

    from ..build import load_checkpoint

    load_checkpoint(model, path)
    optim_path = path.with_suffix(".optim.safetensors")
    if optim_path.exists():
        from safetensors import safe_open

        tensors = load_file(str(optim_path))
        with safe_open(str(optim_path), "pt") as f:
            meta = f.metadata()
        scalars = json.loads(meta["scalars"])
        state: dict = {}
        for key, value in list(tensors.items()) + list(scalars.items()):
            pid, name = key.split(".", 1)
            state.setdefault(int(pid), {})[name] = value
        optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return json.loads(path.with_suffix(".json").read_text())


def train(preset: str, data: str | Path, out: str | Path, config: TrainConfig, resume: bool = False,
          progress: bool = True, log=print, val_data: str | Path | None = None) -> Path:
    """Train ``preset`` on the KITTI-format folder ``data``; checkpoints under ``out``. Returns the last one.

    Validation AP is computed after every epoch on ``val_data`` (a separate folder, its first
    ``config.val_frames`` frames, or all when 0) or, without it, on the last ``config.val_frames`` frames of
    ``data`` held out from training. Each epoch's order and augmentation are seeded by (seed, epoch), so a
    resumed run draws what an uninterrupted one would have."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    out = Path(out)
    dataset, val = _datasets(data, val_data, config)
    model = build_model(preset, seed=config.seed).train()
    if config.init is not None:
        from ..build import load_checkpoint

        load_checkpoint(model, config.init)
    if config.precision == "bf16":
        dense_channels_last(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    database = (ObjectDatabase.from_dataset(dataset, progress=progress) if config.gt_sampling_target else None)
    real = RealScans.from_config(config)
    if real is not None:
        log(f"real scans: {len(real.frames)} frames of {config.real_data} ({', '.join(real.frames.frames)}), "
            f"share {config.real_share}; object bank {real.bank.summary()['objects']}")
    log(f"precision {config.precision} (this CPU {'has' if native_bf16() else 'has no'} native bf16), "
        f"{config.threads} thread(s)")
    if database is not None:
        log(f"object database: {len(database)} objects from {len(dataset)} frames")
    last = out / "last.safetensors"
    state = _starting_state(preset, data, len(dataset), config, last if resume else None, model, optimizer, log)
    run_started = time.time()
    seconds_before = state["seconds"]
    iterator_factory = _progress if progress else (lambda it, **_: it)
    stop = config.max_steps is not None and state["step"] >= config.max_steps
    while state["epoch"] < config.epochs and not stop:
        limit = None if config.max_minutes is None else config.max_minutes * 60
        stop = _train_epoch(model, optimizer, dataset, database, real, config, state, iterator_factory,
                            lambda: seconds_before + time.time() - run_started,
                            lambda: limit is not None and time.time() - run_started > limit)
        if not stop:
            state["epoch"] += 1
            state["epoch_batches"] = 0
        state["seconds"] = seconds_before + time.time() - run_started
        if val is not None and not stop:
            state.setdefault("validation", []).append({"epoch": state["epoch"], "step": state["step"],
                                                       **validate(model, val)})
            log(f"epoch {state['epoch']}: validation {state['validation'][-1]}")
            model.train()
        save_checkpoint(last, model, optimizer, state)
    log(f"finished at epoch {state['epoch']}, step {state['step']}, {state['seconds'] / 60:.1f} min -> {last}")
    return last


def _datasets(data: str | Path, val_data: str | Path | None, config: TrainConfig):
    """``(training set, validation set or None)`` as :func:`train` describes them."""
    dataset = KittiDataset(data)
    val = None
    if val_data is not None:
        val = KittiDataset(val_data)
        if config.val_frames:
            val = KittiDataset(val_data, val.frames[:config.val_frames])
    elif config.val_frames:
        frames = dataset.frames
        dataset = KittiDataset(data, frames[:-config.val_frames])
        val = KittiDataset(data, frames[-config.val_frames:])
    return dataset, val


def _starting_state(preset: str, data: str | Path, train_frames: int, config: TrainConfig, resume_from: Path | None,
                    model, optimizer, log) -> dict:
    """A new run's record, or the one of ``resume_from`` (weights and optimizer loaded) with this part's recipe
    appended."""
    state = {"epoch": 0, "step": 0, "seconds": 0.0, "preset": preset, "data": str(data),
             "data_source": _data_source(data), "train_frames": train_frames, "config": asdict(config),
             "history": []}
    if config.init is not None:
        import hashlib

        state["init_sha256"] = hashlib.sha256(Path(config.init).read_bytes()).hexdigest()
    if resume_from is not None and resume_from.exists():
        state = load_training_state(resume_from, model, optimizer)
        # Each resumed part records its own recipe and data, so a log that spans a data change says so.
        state.setdefault("configs", []).append({"from_step": state["step"], "data": str(data),
                                                "data_source": _data_source(data), **asdict(config)})
        model.train()
        log(f"resumed from {resume_from} at epoch {state['epoch']}, step {state['step']}")
    return state


def _train_epoch(model, optimizer, dataset, database, real: "RealScans | None", config: TrainConfig, state: dict,
                 iterator_factory, elapsed, out_of_time) -> bool:
    """The rest of ``state``'s epoch, batch by batch (from where a mid-epoch stop left it); returns whether the
    run must stop (``config.max_steps`` reached or ``out_of_time()``)."""
    epoch = state["epoch"]
    lr = config.lr * config.lr_decay ** (epoch // config.lr_decay_every)
    for group in optimizer.param_groups:
        group["lr"] = lr
    order = np.random.default_rng([config.seed, epoch]).permutation(len(dataset))
    batches = [order[i:i + config.batch_size] for i in range(0, len(order), config.batch_size)]
    done = state.get("epoch_batches", 0)  # batches of this epoch done before a mid-epoch stop
    bar = iterator_factory(list(enumerate(batches))[done:], desc=f"epoch {epoch + 1}/{config.epochs}")
    for index, batch in bar:
        rng = np.random.default_rng([config.seed, epoch, index])
        samples = [training_sample(dataset[int(i)], database, config, rng, real) for i in batch]
        losses = training_step(model, optimizer, samples, config)
        state["step"] += 1
        state["epoch_batches"] = index + 1
        if hasattr(bar, "set_postfix"):
            bar.set_postfix({k: f"{float(v.detach()):.3f}" for k, v in losses.items() if k != "positives"},
                            refresh=False)
        if state["step"] % 25 == 0:
            state["history"].append({"step": state["step"], "epoch": epoch, "lr": lr,
                                     "seconds": round(elapsed(), 1),
                                     **{k: float(v.detach()) if torch.is_tensor(v) else float(v)
                                        for k, v in losses.items()}})
        if out_of_time() or (config.max_steps is not None and state["step"] >= config.max_steps):
            return True
    return False


def _data_source(data: str | Path) -> str | None:
    """What wrote the training folder: the first line of the generator's ``SYNTH.txt`` (its version, seed and
    frame count), or None for a folder that has none (real or converted data)."""
    marker = Path(data) / "SYNTH.txt"
    return marker.read_text().splitlines()[0].strip() if marker.exists() else None


class RealScans:
    """The real frames of :class:`TrainConfig` (``real_data``, ``real_frames``) and the bank of their objects."""

    def __init__(self, frames: KittiDataset, bank: ObjectBank):
        self.frames = frames
        self.bank = bank

    @classmethod
    def from_config(cls, config: TrainConfig) -> "RealScans | None":
        if config.real_data is None:
            return None
        frames = list(config.real_frames) if config.real_frames else None
        return cls(KittiDataset(config.real_data, frames), ObjectBank.from_kitti(config.real_data, frames))


def training_sample(sample: Sample, database: ObjectDatabase | None, config: TrainConfig,
                     rng: np.random.Generator, real: RealScans | None = None) -> Sample:
    """With real scans: one of them in place of ``sample`` (chance ``config.real_share``), then the bank's
    objects pasted. Then ground-truth sampling (synthetic backgrounds only), object dropout (when on), sensor
    noise (beam dropout against the generator's HDL-64E elevations), and the global flip / rotation / scaling."""
    real_background = False
    if real is not None:  # off, the random stream is the one earlier runs drew
        if config.real_share > 0 and rng.random() < config.real_share:
            sample = real.frames[int(rng.integers(len(real.frames)))]
            real_background = True
        sample = real.bank.paste(sample, rng, config.bank)
    if database is not None and not real_background:
        sample = database.paste(sample, rng, config.gt_sampling_target)
    if config.noise.object_dropout > 0:  # off, the random stream is the one earlier runs drew
        sample = object_dropout(sample, rng, config.noise)
    return augment(sensor_noise(sample, rng, config.noise, ELEVATIONS), rng)


def training_step(model: SingleStageDetector, optimizer: torch.optim.Optimizer, samples: list[Sample],
                  config: TrainConfig) -> dict:
    """One optimizer step on ``samples``; returns the loss terms (float32 tensors)."""
    bf16 = config.precision == "bf16"
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        maps = model([torch.from_numpy(s.points) for s in samples],
                     memory_format=torch.channels_last if bf16 else torch.contiguous_format)
    losses = compute_losses(model, maps, samples, config.weights, giou=config.giou)
    optimizer.zero_grad()
    losses["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
    optimizer.step()
    return losses


def dense_channels_last(model: SingleStageDetector) -> None:
    """The dense 2-D part's 4-D weights channels-last (the sparse backbone's 5-D weights are left alone)."""
    model.backbone_2d.to(memory_format=torch.channels_last)
    model.dense_head.to(memory_format=torch.channels_last)


def _progress(iterable, desc: str):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, unit="batch", dynamic_ncols=True)


@torch.no_grad()
def validate(model: SingleStageDetector, dataset: KittiDataset) -> dict:
    """Car AP (BEV and 3-D at IoU 0.7, 40-point, Moderate) on held-out frames, with the runtime's NMS."""
    from tadp.core.evaluation import evaluate_frames
    from tadp.core.nms import rotated_nms

    model.eval()
    predictions = {}
    for i in range(len(dataset)):
        sample = dataset[i]
        boxes, scores, labels = model.predict(torch.from_numpy(sample.points))
        keep = rotated_nms(boxes.numpy(), scores.numpy(), model.config.post.nms_iou,
                           model.config.post.max_detections)
        predictions[sample.frame] = (boxes.numpy()[keep], scores.numpy()[keep], labels.numpy()[keep])
    return evaluate_frames(dataset.root, predictions, dataset.frames, model.config.class_names)
