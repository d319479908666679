"""The ``tadp`` command. Each subcommand imports its layer lazily, so ``tadp detect`` never loads torch."""

from __future__ import annotations

import argparse
import sys

from tadp import __version__


def _bench_ops(args: argparse.Namespace) -> int:
    from tadp.export.op_benchmark import main

    return main(args)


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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
