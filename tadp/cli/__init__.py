"""The ``tadp`` command. Each subcommand imports its layer lazily, so ``tadp detect`` never loads torch.

One module per command group, each with a ``register(commands)``: :mod:`.model` (export, parity, info,
accuracy), :mod:`.detect` (detect, detect-batch, eval), :mod:`.serve` (serve), :mod:`.train` (synth, train,
average-weights, scan-stats, bench-train) and :mod:`.bench` (bench, bench-ops, bench-serve); what they share in
:mod:`.common`."""

from __future__ import annotations

import argparse
import sys

from tadp import __version__

from . import bench, detect, model, serve, train

__all__ = ["main", "build_parser", "GROUPS"]

GROUPS = (model, detect, serve, train, bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tadp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"tadp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
