"""The ``tadp`` command. Each subcommand imports its layer lazily, so ``tadp detect`` never loads torch."""

from __future__ import annotations

import argparse
import sys

from tadp import __version__


def _bench_ops(args: argparse.Namespace) -> int:
    from tadp.export.op_benchmark import main

    return main(args)


def _default_frame() -> str | None:
    import os
    from pathlib import Path

    root = os.environ.get("TADP_KITTI_DIR")
    frame = Path(root) / "velodyne" / "000008.bin" if root else None
    return str(frame) if frame is not None and frame.exists() else None


def _info(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from tadp.models import build_model
    from tadp.models.info import sparse_pair_flops, stage_costs

    frame = args.frame or _default_frame()
    if frame is None:
        raise SystemExit("tadp info: give --frame FILE.bin (or set TADP_KITTI_DIR to the KITTI folder)")
    torch.set_num_threads(args.threads)
    model = build_model(args.preset, args.checkpoint)
    points = torch.from_numpy(np.fromfile(frame, dtype=np.float32).reshape(-1, 4))
    costs = stage_costs(model, points)
    total_params = sum(c.parameters for c in costs)
    print(f"{args.preset}: {total_params:,} parameters; frame {frame} ({len(points)} points), "
          f"{args.threads} threads")
    print("| stage | parameters | GFLOP | ms (torch eager) |")
    print("|---|---|---|---|")
    for c in costs:
        print(f"| {c.name} | {c.parameters:,} | {c.flops / 1e9:.2f} | {c.milliseconds:.1f} |")
    print(f"| total | {total_params:,} | {sum(c.flops for c in costs) / 1e9:.2f} | "
          f"{sum(c.milliseconds for c in costs):.1f} |")
    print(f"sparse backbone on real neighbour pairs only: {sparse_pair_flops(model, points) / 1e9:.2f} GFLOP")
    return 0


def _synth(args: argparse.Namespace) -> int:
    from tadp.models.training.synth import write_dataset

    out = write_dataset(args.out, args.frames, args.seed)
    print(f"wrote {args.frames} frames (seed {args.seed}) to {out}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from tadp.models.training.train import TrainConfig, train

    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_decay=args.lr_decay,
                         lr_decay_every=args.lr_decay_every, seed=args.seed, threads=args.threads,
                         max_minutes=args.max_minutes, val_frames=args.val_frames)
    train(args.preset, args.data, args.out, config, resume=args.resume)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tadp", description=__doc__)
    parser.add_argument("--version", action="version", version=f"tadp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    bench_ops = commands.add_parser(
        "bench-ops", help="time the op layer on a real frame: ours in torch, ours in onnxruntime, spconv")
    bench_ops.add_argument("frame", help="a KITTI velodyne .bin file")
    bench_ops.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (spconv: 1)")
    bench_ops.add_argument("--repeat", type=int, default=10, help="timed runs per contender (median reported)")
    bench_ops.set_defaults(run=_bench_ops)

    info = commands.add_parser("info", help="parameters and FLOPs per stage of a preset, on a real frame")
    info.add_argument("--preset", default="tadp_kitti_car")
    info.add_argument("--checkpoint", default=None, help=".safetensors or OpenPCDet .pth (weights only)")
    info.add_argument("--frame", default=None, help="KITTI .bin (default: 000008 under $TADP_KITTI_DIR)")
    info.add_argument("--threads", type=int, default=2)
    info.set_defaults(run=_info)

    synth = commands.add_parser("synth", help="write synthetic LiDAR scenes in the KITTI format")
    synth.add_argument("--out", required=True)
    synth.add_argument("--frames", type=int, required=True)
    synth.add_argument("--seed", type=int, default=0)
    synth.set_defaults(run=_synth)

    train = commands.add_parser("train", help="train a preset on a KITTI-format folder")
    train.add_argument("--preset", default="tadp_lite_kitti_car")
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
    train.add_argument("--val-frames", type=int, default=0, help="hold out the last N frames for validation AP")
    train.add_argument("--resume", action="store_true", help="continue from OUT/last.safetensors")
    train.set_defaults(run=_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
