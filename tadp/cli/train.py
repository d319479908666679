"""Training commands: ``synth`` (synthetic KITTI-format scenes), ``train``, ``average-weights``, ``scan-stats``
(scans compared) and ``bench-train`` (f32 against bf16 on the same batches)."""

from __future__ import annotations

import argparse

from .common import DEFAULT_PRESET, precision_option, probability, write_reports

__all__ = ["register"]


def _synth(args: argparse.Namespace) -> int:
    from tadp.models.training.synth import SYNTH_VERSION, is_current, write_dataset

    if args.keep_current and is_current(args.out, args.frames, args.seed):
        print(f"{args.out} already holds {args.frames} frames (seed {args.seed}) of generator version {SYNTH_VERSION}")
        return 0
    out = write_dataset(args.out, args.frames, args.seed)
    print(f"wrote {args.frames} frames (seed {args.seed}) to {out}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from tadp.models.training.object_bank import PasteConfig
    from tadp.models.training.sensor_augment import SensorNoise
    from tadp.models.training.train import TrainConfig, train

    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_decay=args.lr_decay,
                         lr_decay_every=args.lr_decay_every, seed=args.seed, threads=args.threads,
                         max_minutes=args.max_minutes, val_frames=args.val_frames, precision=args.precision,
                         gt_sampling_target=args.gt_sampling, max_steps=args.max_steps,
                         noise=replace(SensorNoise(), object_dropout=args.object_dropout),
                         real_data=args.real, real_frames=tuple(args.real_frames.split(",")) if args.real_frames
                         else None, real_share=args.real_share, init=args.init,
                         bank=replace(PasteConfig(), cars=args.bank_cars, negatives=args.bank_negatives))
    if args.real is None and (args.real_share or args.real_frames):
        raise SystemExit(f"tadp {args.command}: --real-share and --real-frames need --real DIR")
    train(args.preset, args.data, args.out, config, resume=args.resume, val_data=args.val)
    return 0


def _average_weights(args: argparse.Namespace) -> int:
    from tadp.models.training.weight_average import WeightAverageError, average_checkpoints

    try:
        out = average_checkpoints(args.first, args.second, args.weight, args.out)
    except (WeightAverageError, FileNotFoundError) as error:
        raise SystemExit(f"tadp {args.command}: {error}") from None
    print(f"wrote {out}: {1 - args.weight:g} x {args.first} + {args.weight:g} x {args.second} "
          f"(choose its operating threshold again: tadp export --choose-threshold-on DIR)")
    return 0


def _scan_stats(args: argparse.Namespace) -> int:
    from tadp.models.training.scan_stats import format_comparison, scan_stats

    print(format_comparison([scan_stats(folder) for folder in args.folders]))
    return 0


def _bench_train(args: argparse.Namespace) -> int:
    import json

    from tadp.bench.training import compare_precisions, to_markdown

    report = compare_precisions(args.preset, args.data, steps=args.steps, threads=args.threads,
                                gt_sampling=args.gt_sampling, window=args.window)
    markdown = to_markdown(report)
    print(markdown)
    write_reports((args.json, json.dumps(report, indent=1)), (args.markdown, markdown + "\n"))
    return 0


def register(commands) -> None:

    synth = commands.add_parser("synth", help="write synthetic LiDAR scenes in the KITTI format")
    synth.add_argument("--out", required=True)
    synth.add_argument("--frames", type=int, required=True)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--keep-current", action="store_true",
                       help="leave OUT as it is when it already holds these frames from this generator version "
                            "(its SYNTH.txt says so); otherwise (re)write it, an older version's frames removed")
    synth.set_defaults(run=_synth)


    train = commands.add_parser("train", help="train a preset on a KITTI-format folder")
    train.add_argument("--preset", default=DEFAULT_PRESET)
    train.add_argument("--data", required=True, help="folder with velodyne/ label_2/ calib/")
    train.add_argument("--out", default="runs/train", help="checkpoint folder (last.safetensors, .json)")
    train.add_argument("--epochs", type=int, default=60)
    train.add_argument("--batch-size", type=int, default=4)
    train.add_argument("--lr", type=float, default=0.003)
    train.add_argument("--lr-decay", type=float, default=0.4)
    train.add_argument("--lr-decay-every", type=int, default=10, help="epochs between decays")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threads", type=int, default=1)
    train.add_argument("--max-minutes", type=float, default=None, help="stop and save after this much time")
    train.add_argument("--max-steps", type=int, default=None,
                       help="stop and save once this many steps are done in all (resumed runs included)")
    train.add_argument("--val", default=None, help="validation folder (KITTI format): AP after every epoch")
    train.add_argument("--val-frames", type=int, default=0,
                       help="with --val: its first N frames (0: all); without: hold out the last N of --data")
    train.add_argument("--precision", type=precision_option("auto", "f32", "bf16"), default="auto",
                       metavar="{auto,f32,bf16}",
                       help="bf16: forward under bfloat16 autocast (AMX), float32 weights, losses and optimizer; "
                            "auto: bf16 where the CPU has native bf16 (AMX or AVX-512 BF16), else f32")
    train.add_argument("--gt-sampling", type=int, default=15,
                       help="paste objects from other training frames up to this many per frame (0: off)")
    train.add_argument("--object-dropout", type=probability, default=0.0,
                       help="chance per labelled object that its points are thinned by up to half and one of its "
                            "six face pyramids emptied (SE-SSD's shape-aware dropout; 0: off)")
    train.add_argument("--real", default=None, metavar="DIR",
                       help="real labelled KITTI-format scans: their objects pasted into training frames (an object "
                            "bank) and, with --real-share, the scans themselves as backgrounds")
    train.add_argument("--real-frames", default=None, metavar="ID,ID",
                       help="the frames of --real to use (default: all), e.g. to hold one out")
    train.add_argument("--real-share", type=probability, default=0.0,
                       help="chance per sample that a real scan of --real replaces the synthetic frame")
    train.add_argument("--bank-cars", type=int, default=3, help="real cars pasted per frame from --real's bank")
    train.add_argument("--bank-negatives", type=int, default=2,
                       help="real objects of other classes (pedestrians, cyclists) pasted unlabelled per frame")
    train.add_argument("--init", default=None, metavar="CHECKPOINT",
                       help="start from these weights (.safetensors); optimizer and schedule start afresh")
    train.add_argument("--resume", action="store_true", help="continue from OUT/last.safetensors")
    train.set_defaults(run=_train)


    average = commands.add_parser(
        "average-weights", help="interpolate two checkpoints of one preset: (1 - w) x FIRST + w x SECOND")
    average.add_argument("--first", required=True, help=".safetensors checkpoint (e.g. the model fine-tuned from)")
    average.add_argument("--second", required=True,
                         help=".safetensors checkpoint (e.g. the fine-tuned one; its optimizer moments and "
                              "training record go with the result)")
    average.add_argument("--weight", type=probability, required=True,
                         help="w in [0, 1], the second checkpoint's share")
    average.add_argument("--out", required=True, help="the averaged .safetensors checkpoint")
    average.set_defaults(run=_average_weights)


    stats = commands.add_parser(
        "scan-stats", help="compare KITTI-format folders (e.g. synthetic and real): points per car by range, "
                           "reflectance, ground share, occlusion")
    stats.add_argument("folders", nargs="+", help="folders with velodyne/ label_2/ calib/")
    stats.set_defaults(run=_scan_stats)


    bench_train = commands.add_parser(
        "bench-train", help="training throughput and loss curves, f32 against bf16, on the same batches")
    bench_train.add_argument("--preset", default=DEFAULT_PRESET)
    bench_train.add_argument("--data", required=True, help="training folder (KITTI format; synthetic)")
    bench_train.add_argument("--steps", type=int, default=200, help="optimizer steps per precision")
    bench_train.add_argument("--window", type=int, default=50, help="steps per loss-mean window")
    bench_train.add_argument("--threads", type=int, default=1)
    bench_train.add_argument("--gt-sampling", type=int, default=15)
    bench_train.add_argument("--json", default=None)
    bench_train.add_argument("--markdown", default=None)
    bench_train.set_defaults(run=_bench_train)
