"""Benchmark commands: ``bench`` (onnxruntime against PyTorch eager and spconv, per stage, on the real frames),
``bench-ops`` (the op layer alone) and ``bench-serve`` (the service's throughput, and its soak)."""

from __future__ import annotations

import argparse

from .common import DEFAULT_ONNX, DEFAULT_PRESET, default_checkpoint, kitti_frames, write_reports

__all__ = ["register"]


def _bench(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.bench.run import run_benchmark, to_markdown
    from tadp.core.cloud_formats import read_cloud

    paths = kitti_frames()
    if not paths:
        raise SystemExit("tadp bench: needs the KITTI frames (set TADP_KITTI_DIR)")
    wanted = ["000008", "000001"] if args.quick else [Path(p).stem for p in paths]
    frames = {f"KITTI {Path(p).stem}": read_cloud(p) for p in paths if Path(p).stem in wanted}
    presets = ["tiny"] if args.quick else (args.preset or [DEFAULT_PRESET])
    for spec in args.openpcdet_config or []:  # refused before the presets' minutes, not after them
        _check_openpcdet(spec)
    reports, sections = [], []
    for index, preset in enumerate(presets):
        checkpoint = None if args.quick else (args.checkpoint or default_checkpoint(preset))
        # The service serves one file: it is loaded once, with the first preset.
        requests = 2 if args.quick else (args.requests if index == 0 else 0)
        report = run_benchmark(preset, checkpoint, frames, threads=args.threads,
                               repeat=1 if args.quick else args.repeat, quick=args.quick, service_requests=requests)
        reports.append(report)
        sections.append(f"### `{preset}`\n\n" + to_markdown(report))
        print(sections[-1], flush=True)
    for spec in args.openpcdet_config or []:
        report = _openpcdet_report(spec, frames, args)
        reports.append(report)
        sections.append(f"### `{report['preset']}`\n\n" + to_markdown(report))
        print(sections[-1], flush=True)
    if len(reports) > 1:
        from tadp.bench.run import share_run_peaks

        share_run_peaks(reports)
        sections = [f"### `{r['preset']}`\n\n" + to_markdown(r) for r in reports]
    text = "\n\n".join(sections)
    page = None
    if args.page:
        from tadp.bench.pages import PERFORMANCE_COMMAND, page_stamp, performance_page

        page = performance_page(reports, page_stamp(PERFORMANCE_COMMAND, reports[0]["machine"]))
    write_reports((args.json, json.dumps(reports if len(reports) > 1 else reports[0], indent=2)),
                  (args.markdown, text + "\n"), (args.page, page))
    return 0


def _check_openpcdet(spec: str) -> None:
    """``CFG[=CKPT]``: the config readable and supported, reading the frames' 4 columns; the checkpoint a file."""
    from pathlib import Path

    from tadp.models.openpcdet import OpenPCDetConfigError, detector_config_from_openpcdet, read_openpcdet_yaml

    config, _, checkpoint = spec.partition("=")
    try:
        model = detector_config_from_openpcdet(read_openpcdet_yaml(config), Path(config).stem)
    except (OpenPCDetConfigError, OSError) as error:
        raise SystemExit(f"tadp bench: --openpcdet-config {spec}: {error}") from None
    if model.point_features != 4:
        raise SystemExit(f"tadp bench: --openpcdet-config {spec}: the model reads {model.point_features} point "
                         "columns; the benchmark's KITTI frames have 4 (x, y, z, intensity)")
    if checkpoint and not Path(checkpoint).is_file():
        raise SystemExit(f"tadp bench: --openpcdet-config {spec}: no checkpoint file {checkpoint}")


def _openpcdet_report(spec: str, frames: dict, args: argparse.Namespace) -> dict:
    """One ``--openpcdet-config CFG[=CKPT]``; an unusable config, checkpoint or point layout ends the command with
    its reason."""
    from tadp.bench.run import openpcdet_benchmark
    from tadp.models.build import CheckpointError
    from tadp.models.openpcdet import OpenPCDetConfigError

    config, _, checkpoint = spec.partition("=")
    try:
        return openpcdet_benchmark(config, checkpoint or None, frames, threads=args.threads,
                                   repeat=1 if args.quick else args.repeat, quick=args.quick)
    except (OpenPCDetConfigError, CheckpointError, OSError, ValueError) as error:
        raise SystemExit(f"tadp bench: --openpcdet-config {spec}: {error}") from None


def _bench_ops(args: argparse.Namespace) -> int:
    from tadp.bench.ops import main

    return main(args)


def _bench_serve(args: argparse.Namespace) -> int:
    import json

    from tadp.bench.service_load import compare_services
    from tadp.core.cloud_formats import read_cloud

    paths = kitti_frames()
    if not paths:
        raise SystemExit("tadp bench-serve: needs the KITTI frames (set TADP_KITTI_DIR)")
    if args.soak:
        from tadp.bench import soak

        result = soak.soak(args.onnx, [read_cloud(p) for p in paths], args.soak, clients=args.soak_clients,
                           slow_clients=args.slow_clients, threads=args.threads)
        print(soak.write(result, args.json, args.markdown), end="")
        return 0
    setups = {f"tadp serve, {args.threads} threads": ([], args.threads)}
    if args.ray:
        for replicas in args.ray:
            threads = max(1, args.threads // replicas)
            setups[f"--ray --replicas {replicas} --threads {threads}"] = (["--ray", "--replicas", str(replicas)],
                                                                           threads)
    protocols = ("detect", "v2") if args.v2 else ("detect",)
    results = compare_services(args.onnx, [read_cloud(p) for p in paths], setups, rounds=args.rounds,
                               protocols=protocols)
    print("| | 1 client: req/s, p50 | 4 clients: req/s, p50 |\n|---|---|---|")
    for name, row in results.items():
        print(f"| `{name}` | " + " | ".join(f"{row[c]['requests_per_s']:.2f}, {row[c]['p50_ms']:.0f} ms"
                                           for c in ("1", "4")) + " |")
    write_reports((args.json, json.dumps(results, indent=2)))
    return 0


def register(commands) -> None:

    bench = commands.add_parser("bench", help="onnxruntime vs PyTorch vs spconv, per stage, on the real frames")
    bench.add_argument("--preset", action="append", default=None,
                       help=f"repeat for several presets side by side (default: {DEFAULT_PRESET})")
    bench.add_argument("--checkpoint", default=None)
    bench.add_argument("--openpcdet-config", action="append", default=None, metavar="CFG.yaml[=CKPT.pth]",
                       help="also benchmark this OpenPCDet model (repeatable), float32 and int8 per stage; without "
                            "=CKPT its fixed-seed initialisation (timing only)")
    bench.add_argument("--quick", action="store_true", help="smoke mode: tiny preset, two frames, one run")
    bench.add_argument("--threads", type=int, default=2)
    bench.add_argument("--repeat", type=int, default=5)
    bench.add_argument("--requests", type=int, default=10, help="requests per client in the service load test")
    bench.add_argument("--json", default=None)
    bench.add_argument("--markdown", default=None)
    bench.add_argument("--page", default=None, metavar="docs/performance.md",
                       help="also write the docs page: the tables under a stamp naming the commit and the machine")
    bench.set_defaults(run=_bench)

    bench_ops = commands.add_parser(
        "bench-ops", help="time the op layer on a real frame: ours in torch, ours in onnxruntime, spconv")
    bench_ops.add_argument("frame", help="a KITTI velodyne .bin file")
    bench_ops.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (spconv: 1)")
    bench_ops.add_argument("--repeat", type=int, default=10, help="timed runs per contender (median reported)")
    bench_ops.set_defaults(run=_bench_ops)


    bench_serve = commands.add_parser(
        "bench-serve", help="POST /detect (and --v2: Open Inference Protocol) throughput of tadp serve against "
                            "tadp serve --ray, on the real frames")
    bench_serve.add_argument("--onnx", default=DEFAULT_ONNX)
    bench_serve.add_argument("--threads", type=int, default=2, help="threads in all, shared by a set-up's replicas")
    bench_serve.add_argument("--ray", type=int, action="append", default=None, metavar="REPLICAS",
                             help="also time tadp serve --ray with this many replicas (repeatable)")
    bench_serve.add_argument("--rounds", type=int, default=6, help="each frame is posted this many times")
    bench_serve.add_argument("--v2", action="store_true",
                             help="also post each frame to the Open Inference Protocol's infer (binary tensors "
                                  "both ways) on the same server, alternated with /detect")
    bench_serve.add_argument("--json", default=None)
    bench_serve.add_argument("--soak", type=float, default=None, metavar="MINUTES",
                             help="instead, a soak: mixed real frames, V2 requests, bad bodies and slow clients for "
                                  "MINUTES, reported per minute (answers by status, p50/p99, RSS and its slope, "
                                  "open file descriptors, errors by cause)")
    bench_serve.add_argument("--soak-clients", type=int, default=4, help="normal clients of the soak")
    bench_serve.add_argument("--slow-clients", type=int, default=4, help="trickling uploads at any time of the soak")
    bench_serve.add_argument("--markdown", default=None, help="the soak's table, as a file")
    bench_serve.set_defaults(run=_bench_serve)
