"""The ``tadp`` command. Each subcommand imports its layer lazily, so ``tadp detect`` never loads torch."""

from __future__ import annotations

import argparse
import sys

from tadp import __version__


def _bench_ops(args: argparse.Namespace) -> int:
    from tadp.bench.ops import main

    return main(args)


def _bench_train(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.bench.training import compare_precisions, to_markdown

    report = compare_precisions(args.preset, args.data, steps=args.steps, threads=args.threads,
                                gt_sampling=args.gt_sampling, window=args.window)
    markdown = to_markdown(report)
    print(markdown)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown + "\n")
    return 0


def _accuracy(args: argparse.Namespace) -> int:
    import json
    import os
    from pathlib import Path

    from tadp.bench.accuracy import compare_runtimes, to_markdown

    files = {"fp32": args.onnx} | ({"int8": args.int8} if args.int8 else {})
    kitti = args.kitti or os.environ.get("TADP_KITTI_DIR") or None
    report = compare_runtimes(files, args.val, kitti, val_frames=args.val_frames, threads=args.threads)
    markdown = to_markdown(report)
    print(markdown)
    for path, text in ((args.json, json.dumps(report, indent=1)), (args.markdown, markdown + "\n")):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text)
    return 0


def _scan_stats(args: argparse.Namespace) -> int:
    from tadp.models.training.scan_stats import format_comparison, scan_stats

    print(format_comparison([scan_stats(folder) for folder in args.folders]))
    return 0


def _default_frame() -> str | None:
    import os
    from pathlib import Path

    root = os.environ.get("TADP_KITTI_DIR")
    frame = Path(root) / "velodyne" / "000008.bin" if root else None
    return str(frame) if frame is not None and frame.exists() else None


def _info(args: argparse.Namespace) -> int:
    import torch

    from tadp.core.cloud_formats import read_cloud
    from tadp.models.info import sparse_pair_flops, stage_costs

    frame = args.frame or _default_frame()
    if frame is None:
        raise SystemExit("tadp info: give --frame FILE.bin (or set TADP_KITTI_DIR to the KITTI folder)")
    torch.set_num_threads(args.threads)
    model, name = _model_from_args(args, default_weights=False)
    # A KITTI frame; a model that reads more columns (a timestamp) gets zeros there.
    points = torch.from_numpy(_with_columns(read_cloud(frame), model.config.point_features))
    costs = stage_costs(model, points)
    total_params = sum(c.parameters for c in costs)
    print(f"{name}: {total_params:,} parameters; frame {frame} ({len(points)} points), "
          f"{args.threads} threads")
    print("| stage | parameters | GFLOP | ms (torch eager) |")
    print("|---|---|---|---|")
    for c in costs:
        print(f"| {c.name} | {c.parameters:,} | {c.flops / 1e9:.2f} | {c.milliseconds:.1f} |")
    print(f"| total | {total_params:,} | {sum(c.flops for c in costs) / 1e9:.2f} | "
          f"{sum(c.milliseconds for c in costs):.1f} |")
    if model.backbone_3d is not None:  # PointPillars has no sparse convolutions
        print(f"sparse backbone on real neighbour pairs only: {sparse_pair_flops(model, points) / 1e9:.2f} GFLOP")
    return 0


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

    from tadp.models.training.sensor_augment import SensorNoise
    from tadp.models.training.train import TrainConfig, train

    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_decay=args.lr_decay,
                         lr_decay_every=args.lr_decay_every, seed=args.seed, threads=args.threads,
                         max_minutes=args.max_minutes, val_frames=args.val_frames, precision=args.precision,
                         gt_sampling_target=args.gt_sampling, max_steps=args.max_steps,
                         noise=replace(SensorNoise(), object_dropout=args.object_dropout))
    train(args.preset, args.data, args.out, config, resume=args.resume, val_data=args.val)
    return 0


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def _average_weights(args: argparse.Namespace) -> int:
    from tadp.models.training.weight_average import WeightAverageError, average_checkpoints

    try:
        out = average_checkpoints(args.first, args.second, args.weight, args.out)
    except (WeightAverageError, FileNotFoundError) as error:
        raise SystemExit(f"tadp {args.command}: {error}") from None
    print(f"wrote {out}: {1 - args.weight:g} x {args.first} + {args.weight:g} x {args.second} "
          f"(choose its operating threshold again: tadp export --choose-threshold-on DIR)")
    return 0


DEFAULT_PRESET = "tadp_lite_kitti_car"
OPENPCDET_HELP = ("an OpenPCDet model config (e.g. cfgs/kitti_models/second.yaml; _BASE_CONFIG_ found beside it or "
                  "above) instead of --preset; --checkpoint is then its .pth (model_state loaded strictly)")
DEFAULT_ONNX = f"artifacts/{DEFAULT_PRESET}.onnx"


def _default_checkpoint(preset: str) -> str | None:
    from tadp.models.build import default_checkpoint

    path = default_checkpoint(preset)
    return str(path) if path is not None else None


def _model_from_args(args: argparse.Namespace, default_weights: bool = True):
    """The model ``--preset`` or ``--openpcdet-config`` names, with ``--checkpoint`` (a preset falls back to its
    shipped checkpoint when ``default_weights``; ``none``: the fixed-seed initialisation). Returns
    ``(model, name)``; an unusable config or checkpoint ends the command with its reason."""
    from tadp.models.build import CheckpointError, build_model

    checkpoint = args.checkpoint if args.checkpoint != "none" else None
    config_path = getattr(args, "openpcdet_config", None)
    try:
        if config_path is not None:
            from pathlib import Path

            from tadp.models.openpcdet import OpenPCDetConfigError, build_model_from_openpcdet

            try:
                return build_model_from_openpcdet(config_path, checkpoint), Path(config_path).stem
            except OpenPCDetConfigError as error:
                raise SystemExit(f"tadp {args.command}: {error}") from None
        if args.checkpoint is None and default_weights:
            checkpoint = _default_checkpoint(args.preset)
        return build_model(args.preset, checkpoint), args.preset
    except CheckpointError as error:
        raise SystemExit(f"tadp {args.command}: {error}") from None


def _kitti_frames() -> list[str]:
    import os
    from pathlib import Path

    for root in (os.environ.get("TADP_KITTI_DIR"), "../shared/data/kitti"):
        if root and (Path(root) / "velodyne").is_dir():
            return sorted(str(p) for p in (Path(root) / "velodyne").glob("*.bin"))
    return []


def _export(args: argparse.Namespace) -> int:
    from tadp.core.kitti import fov_mask
    from tadp.export.onnx_export import export_onnx
    from tadp.models.training.synth import KITTI_CALIBRATION, generate_frame

    config_path = getattr(args, "openpcdet_config", None)
    if config_path is None and args.checkpoint is None:
        args.checkpoint = _default_checkpoint(args.preset) or "none"
    checkpoint = args.checkpoint if args.checkpoint not in (None, "none") else None
    model, name = _model_from_args(args)
    if checkpoint is None:
        print(f"note: no checkpoint for {name}: exporting a fixed-seed initialisation (NOT TRAINED); "
              f"the file's metadata says so")
    # The trace input only has to exercise the graph; its size is a dynamic axis. A synthetic frame keeps
    # `make export` independent of the KITTI data.
    points, _ = generate_frame(0)
    points = points[fov_mask(points, KITTI_CALIBRATION)]
    points = _with_columns(points, model.config.point_features)
    source = {}
    if config_path is not None:
        from tadp.models.openpcdet import openpcdet_source

        source = openpcdet_source(config_path)
    if getattr(args, "precision", "fp32") == "fp32":
        out = args.out or f"artifacts/{name}.onnx"
        report = export_onnx(model, out, points, checkpoint=checkpoint, source=source)
        print(report.summary())
        print(f"weights: {report.metadata['tadp.weights']}")
        _operating_threshold(out, getattr(args, "choose_threshold_on", None),
                             checkpoint if getattr(args, "record_in_checkpoint", False) else None)
        return 0
    import tempfile
    from pathlib import Path

    from tadp.export.quantize import calibration_clouds, calibration_record, quantize_int8

    out = args.out or f"artifacts/{name}.int8.onnx"
    with tempfile.TemporaryDirectory() as scratch:
        fp32 = Path(scratch) / "fp32.onnx"
        print(export_onnx(model, fp32, points, checkpoint=checkpoint, source=source).summary())
        clouds = calibration_clouds(args.calibration_frames)
        report = quantize_int8(fp32, out, clouds, method=args.calibration_method,
                               calibration=calibration_record(len(clouds)), scope=args.int8_scope)
    print(report.summary())
    _operating_threshold(out, args.choose_threshold_on)
    return 0


def _with_columns(points, columns: int):
    """A generated (x, y, z, reflectance) scan with the model's column count: extra columns are zero (a single
    sweep's time offset)."""
    import numpy as np

    if columns == points.shape[1]:
        return points
    return np.concatenate([points, np.zeros((len(points), columns - points.shape[1]), np.float32)], axis=1)


def _operating_threshold(path: str, split: str | None, checkpoint=None) -> None:
    if split is None:
        return
    from tadp.export.threshold import choose_operating_threshold, record_in_checkpoint, write_operating_threshold

    record = choose_operating_threshold(path, split)
    write_operating_threshold(path, record)
    if checkpoint is not None:
        record_in_checkpoint(checkpoint, record)
        print(f"recorded in {checkpoint}: later exports of it carry the threshold")
    best = record["at_value"]
    print(f"operating threshold {record['value']} (chosen on {record['frames']} frames of {split}: "
          f"{best['found']} of {best['total']} cars found, {best['false_positives']} false positives, "
          f"F1 {best['f1']:.3f})")


def _parity(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from tadp.core.cloud_formats import read_cloud
    from tadp.export.parity import robustness_clouds, run_parity
    from tadp.runtime.metadata import ModelMetadata
    from tadp.runtime.session import create_session

    frames = args.frames or _kitti_frames()
    if not frames:
        raise SystemExit("tadp parity: no frames: pass --frames FILE.bin ... or set TADP_KITTI_DIR")
    meta = ModelMetadata.from_props(create_session(args.onnx).get_modelmeta().custom_metadata_map)
    extra = meta.point_columns[4:]  # read after x, y, z, intensity (.bin: the next values, --point-dim)
    clouds = {Path(f).stem: read_cloud(f, args.point_dim or meta.columns, extra) for f in frames}
    if not args.no_robustness:
        clouds |= robustness_clouds(next(iter(clouds.values())), np.random.default_rng(0))
    if args.openpcdet_config is not None:
        from tadp.models.openpcdet import (OpenPCDetConfigError, detector_config_from_openpcdet,
                                           read_openpcdet_yaml)

        try:
            config = detector_config_from_openpcdet(read_openpcdet_yaml(args.openpcdet_config), meta.preset)
        except OpenPCDetConfigError as error:
            raise SystemExit(f"tadp parity: {error}") from None
        if config.to_dict() != meta.config:
            raise SystemExit(f"tadp parity: {args.onnx} was not exported from {args.openpcdet_config} (the model "
                             f"configs differ)")
    checkpoint = args.checkpoint
    if checkpoint is None:
        checkpoint = _default_checkpoint(meta.preset) if meta.checkpoint_sha256 else None
    report = run_parity(args.onnx, clouds, checkpoint=checkpoint, tolerance=args.tolerance, threads=args.threads,
                        runtime=args.runtime, precision=args.precision)
    print(report.summary())
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(report.to_json())
    return 0 if report.ok else 1


def _detect(args: argparse.Namespace) -> int:
    from tadp.cli_detect import main

    return main(args)


def _detect_batch(args: argparse.Namespace) -> int:
    from tadp.cli_batch import main

    return main(args)


def _eval(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.core.evaluation import FrameAnnotations, evaluate_folders, format_table, recall_summary
    from tadp.core.kitti import read_labels

    classes = tuple(args.classes.split(","))
    results = evaluate_folders(args.gt, args.pred, classes)
    print(format_table(results))

    labels = Path(args.gt) / "label_2" if (Path(args.gt) / "label_2").is_dir() else Path(args.gt)
    frames = sorted(p.stem for p in labels.glob("*.txt"))
    read = lambda folder, f: FrameAnnotations.from_objects(
        read_labels(folder / f"{f}.txt") if (folder / f"{f}.txt").exists() else [])
    summary = recall_summary([read(labels, f) for f in frames], [read(Path(args.pred), f) for f in frames],
                             classes[0])
    results["recall_summary"] = summary
    print(f"{summary['class']}: {summary['found']} of {summary['total']} labelled boxes found at BEV IoU >= "
          f"{summary['min_iou']}; {summary['false_positives']} false positives")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


class _Refusal(Exception):
    """A start-up fault said in one line (what and where); ``tadp serve`` exits 2 with it."""


def _load_for_serving(settings, explicit_path: bool):
    """The checked Detector for ``settings.model_path``, or a :class:`_Refusal` that says what is wrong."""
    from pathlib import Path

    from tadp.runtime.contract import ContractError
    from tadp.runtime.detector import Detector
    from tadp.runtime.openvino_backend import OpenVinoCompileError

    path = Path(settings.model_path)
    if not path.exists():
        if explicit_path or settings.model_path != DEFAULT_ONNX:
            raise _Refusal(f"no such file: {path}; make one with `make export` or `tadp export --preset NAME "
                           f"--out {path}`")
        print(f"{path} is missing: exporting {DEFAULT_PRESET} first (make export)", file=sys.stderr)
        _export(argparse.Namespace(preset=DEFAULT_PRESET, checkpoint=None, out=str(path)))
    if path.is_dir():
        raise _Refusal(f"{path} is a folder, not an ONNX file")
    try:
        return Detector(path, threads=settings.threads, memory_arena=settings.memory_arena,
                        runtime=settings.runtime, precision=settings.precision)
    except ContractError as error:
        raise _Refusal(f"{path} is not a tadp detector: its interface breaks the contract ({error})") from error
    except ImportError as error:  # runtime openvino without the extra installed
        raise _Refusal(str(error)) from error
    except OpenVinoCompileError as error:  # a readable file OpenVINO cannot run at this precision on this CPU
        raise _Refusal(str(error)) from error
    except OSError as error:
        raise _Refusal(f"cannot read {path}: {error.strerror or error}") from error
    except Exception as error:  # onnxruntime's own errors (InvalidProtobuf, Fail, ...) and metadata errors
        first_line = (str(error).strip().splitlines() or [""])[0][:300]
        raise _Refusal(f"cannot load {path} as an ONNX model ({type(error).__name__}: {first_line})") from error


def _serve(args: argparse.Namespace) -> int:
    import logging
    import os

    from tadp.service.settings import Settings

    overrides = {k: v for k, v in (("model_path", args.onnx), ("host", args.host), ("port", args.port),
                                   ("threads", args.threads), ("runtime", args.runtime),
                                   ("precision", args.precision)) if v is not None}
    try:
        settings = Settings(**overrides)
        if not settings.memory_arena:
            from tadp.service.memory import return_large_buffers_to_the_os

            return_large_buffers_to_the_os()
        detector = _load_for_serving(settings, explicit_path=args.onnx is not None)
    except (_Refusal, ValueError) as error:  # pydantic's ValidationError is a ValueError
        if args.debug:
            raise
        message = str(error) if isinstance(error, _Refusal) else "invalid setting: " + " ".join(str(error).split())
        print(f"tadp serve: {message}", file=sys.stderr)
        return 2
    if args.ray:  # the file was checked here; the replicas open their own copies
        del detector
        return _serve_on_ray(args, settings)
    import uvicorn

    from tadp.service.app import create_app

    level = "debug" if args.debug else os.environ.get("TADP_LOG", "info")
    logging.basicConfig(level=level.upper(), format="%(levelname)s %(name)s: %(message)s")
    from tadp.service.connections import bounded_protocol

    app = create_app(settings, detector)
    errors = app.state.tadp.metrics.errors
    protocol = bounded_protocol(settings.header_timeout_s, errors.labels("header_timeout").inc,
                                errors.labels("shutdown").inc)
    uvicorn.run(app, host=settings.host, port=settings.port, http=protocol,
                timeout_graceful_shutdown=settings.graceful_shutdown_s, timeout_keep_alive=settings.keep_alive_timeout_s,
                limit_concurrency=settings.max_connections, log_level=level)
    return 0


def _serve_on_ray(args: argparse.Namespace, settings) -> int:
    try:
        from tadp.service.ray_serve import ClusterTooSmall, ScaleOut, serve_on_ray
    except ImportError as error:
        print(f"tadp serve: --ray needs Ray Serve: pip install 'tadp[ray]' ({error})", file=sys.stderr)
        return 2
    try:
        scale = ScaleOut(replicas=args.replicas, min_replicas=args.min_replicas, max_replicas=args.max_replicas)
    except ValueError as error:
        print(f"tadp serve: {error}", file=sys.stderr)
        return 2

    def ready(url: str) -> None:
        count = (f"{scale.min_replicas}-{scale.max_replicas} (autoscaling)" if scale.autoscaling
                 else str(scale.replicas))
        print(f"tadp serve: {count} model replicas x {settings.threads} thread(s) on Ray, at {url}", file=sys.stderr,
              flush=True)

    try:
        serve_on_ray(settings, scale, address=args.address, debug=args.debug, on_ready=ready)
    except (ClusterTooSmall, ConnectionError) as error:
        if args.debug:
            raise
        print(f"tadp serve: {error}", file=sys.stderr)
        return 2
    return 0


def _bench_serve(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.bench.service_load import compare_services
    from tadp.core.cloud_formats import read_cloud

    paths = _kitti_frames()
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
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def _bench(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.bench.run import run_benchmark, to_markdown
    from tadp.core.cloud_formats import read_cloud

    paths = _kitti_frames()
    if not paths:
        raise SystemExit("tadp bench: needs the KITTI frames (set TADP_KITTI_DIR)")
    wanted = ["000008", "000001"] if args.quick else [Path(p).stem for p in paths]
    frames = {f"KITTI {Path(p).stem}": read_cloud(p) for p in paths if Path(p).stem in wanted}
    presets = ["tiny"] if args.quick else (args.preset or [DEFAULT_PRESET])
    reports, sections = [], []
    for index, preset in enumerate(presets):
        checkpoint = None if args.quick else (args.checkpoint or _default_checkpoint(preset))
        # The service serves one file: it is loaded once, with the first preset.
        requests = 2 if args.quick else (args.requests if index == 0 else 0)
        report = run_benchmark(preset, checkpoint, frames, threads=args.threads,
                               repeat=1 if args.quick else args.repeat, quick=args.quick, service_requests=requests)
        reports.append(report)
        sections.append(f"### `{preset}`\n\n" + to_markdown(report))
        print(sections[-1], flush=True)
    text = "\n\n".join(sections)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(reports if len(reports) > 1 else reports[0], indent=2))
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tadp.core.cloud_formats import FORMATS
    from tadp.core.cloud_formats import suffixes as format_suffixes

    suffixes = ", ".join(format_suffixes())
    parser = argparse.ArgumentParser(prog="tadp", description=__doc__)
    parser.add_argument("--version", action="version", version=f"tadp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    bench_ops = commands.add_parser(
        "bench-ops", help="time the op layer on a real frame: ours in torch, ours in onnxruntime, spconv")
    bench_ops.add_argument("frame", help="a KITTI velodyne .bin file")
    bench_ops.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (spconv: 1)")
    bench_ops.add_argument("--repeat", type=int, default=10, help="timed runs per contender (median reported)")
    bench_ops.set_defaults(run=_bench_ops)

    bench_train = commands.add_parser(
        "bench-train", help="training throughput and loss curves, fp32 against bf16, on the same batches")
    bench_train.add_argument("--preset", default=DEFAULT_PRESET)
    bench_train.add_argument("--data", required=True, help="training folder (KITTI format; synthetic)")
    bench_train.add_argument("--steps", type=int, default=200, help="optimizer steps per precision")
    bench_train.add_argument("--window", type=int, default=50, help="steps per loss-mean window")
    bench_train.add_argument("--threads", type=int, default=1)
    bench_train.add_argument("--gt-sampling", type=int, default=15)
    bench_train.add_argument("--json", default=None)
    bench_train.add_argument("--markdown", default=None)
    bench_train.set_defaults(run=_bench_train)

    accuracy = commands.add_parser(
        "accuracy", help="every runtime x precision against float32 onnxruntime: boxes matched, AP40, real recall")
    accuracy.add_argument("--onnx", default=DEFAULT_ONNX, help="the float32 file (the reference)")
    accuracy.add_argument("--int8", default=None, help="its int8 file (tadp export --precision int8)")
    accuracy.add_argument("--val", required=True, help="held-out synthetic split (KITTI format)")
    accuracy.add_argument("--val-frames", type=int, default=None, help="its first N frames (default: all)")
    accuracy.add_argument("--kitti", default=None, help="real frames for the recall (default: $TADP_KITTI_DIR)")
    accuracy.add_argument("--threads", type=int, default=2)
    accuracy.add_argument("--json", default=None)
    accuracy.add_argument("--markdown", default=None)
    accuracy.set_defaults(run=_accuracy)

    stats = commands.add_parser(
        "scan-stats", help="compare KITTI-format folders (e.g. synthetic and real): points per car by range, "
                           "reflectance, ground share, occlusion")
    stats.add_argument("folders", nargs="+", help="folders with velodyne/ label_2/ calib/")
    stats.set_defaults(run=_scan_stats)

    info = commands.add_parser("info", help="parameters and FLOPs per stage of a preset, on a real frame")
    info.add_argument("--preset", default="tadp_kitti_car")
    info.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml", help=OPENPCDET_HELP)
    info.add_argument("--checkpoint", default=None, help=".safetensors or OpenPCDet .pth (weights only)")
    info.add_argument("--frame", default=None, help="KITTI .bin (default: 000008 under $TADP_KITTI_DIR)")
    info.add_argument("--threads", type=int, default=2)
    info.set_defaults(run=_info)

    export = commands.add_parser("export", help="write the standard-operator ONNX file of a preset")
    export.add_argument("--preset", default=DEFAULT_PRESET)
    export.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml", help=OPENPCDET_HELP)
    export.add_argument("--checkpoint", default=None,
                        help="weights: .safetensors or OpenPCDet .pth (default: checkpoints/<preset>.safetensors "
                             "if present; 'none' for the fixed-seed initialisation)")
    export.add_argument("--out", default=None,
                        help="default: artifacts/<preset or config name>.onnx (.int8.onnx for int8)")
    export.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                        help="int8: static QDQ quantization of Conv / ConvTranspose / MatMul, calibrated on "
                             "generated scans; the integer plumbing stays exact")
    export.add_argument("--calibration-frames", type=int, default=32, help="int8: generated calibration scans")
    export.add_argument("--int8-scope", choices=("sparse", "all"), default="sparse",
                        help="int8: the sparse gather-GEMMs only (default), or the dense 2-D network too (see "
                             "docs/runtimes.md: the shipped checkpoint's activation ranges defeat per-tensor int8 there)")
    export.add_argument("--choose-threshold-on", default=None, metavar="DIR",
                        help="a held-out split (KITTI format; the synthetic validation frames, never the test "
                             "frames): the F1-best score threshold is recorded as the file's operating threshold")
    export.add_argument("--record-in-checkpoint", action="store_true",
                        help="with --choose-threshold-on: also record it in the .safetensors checkpoint")
    export.add_argument("--calibration-method", choices=("moving-average", "minmax"), default="moving-average",
                        help="int8: activation ranges by moving-average or plain min / max over the frames")
    export.set_defaults(run=_export)

    parity = commands.add_parser("parity", help="prove the ONNX file computes what the PyTorch model computes")
    parity.add_argument("--onnx", default=DEFAULT_ONNX)
    parity.add_argument("--checkpoint", default=None, help="the checkpoint the file was exported from")
    parity.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml",
                        help="check that the file was exported from this OpenPCDet config")
    parity.add_argument("--frames", nargs="*", default=None, help="KITTI .bin files (default: $TADP_KITTI_DIR)")
    parity.add_argument("--point-dim", type=int, default=None,
                        help=".bin files: float32 values per point (default: the columns the model reads)")
    parity.add_argument("--no-robustness", action="store_true", help="skip the empty / NaN / over-cap clouds")
    parity.add_argument("--tolerance", type=float, default=None,
                        help="stage bound (default: the precision's gate: f32 1e-4, bf16 0.25; int8 files: none)")
    parity.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime")
    parity.add_argument("--precision", choices=("f32", "bf16"), default="f32", help="bf16: with --runtime openvino")
    parity.add_argument("--threads", type=int, default=2)
    parity.add_argument("--report", default=None, help="write the JSON report here")
    parity.set_defaults(run=_parity)

    detect = commands.add_parser("detect", help=f"detect objects in point clouds ({suffixes})")
    detect.add_argument("files", nargs="+", help="; ".join(f"{', '.join(f.suffixes)}: {f.doc}" for f in FORMATS))
    detect.add_argument("--onnx", default=DEFAULT_ONNX)
    detect.add_argument("--backend", choices=["onnx", "torch"], default="onnx")
    detect.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime",
                        help="onnx backend: the runtime (openvino needs the extra: pip install 'tadp[openvino]')")
    detect.add_argument("--precision", choices=("f32", "bf16"), default="f32",
                        help="onnx backend: floating-point arithmetic; bf16 (AMX) with --runtime openvino")
    detect.add_argument("--preset", default=DEFAULT_PRESET, help="torch backend: the preset")
    detect.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml",
                        help="torch backend: an OpenPCDet model config instead of a preset")
    detect.add_argument("--checkpoint", default=None,
                        help="torch backend: weights (default: checkpoints/<preset>.safetensors, as tadp export)")
    detect.add_argument("--threads", type=int, default=None)
    detect.add_argument("--score-threshold", type=float, default=None)
    detect.add_argument("--nms-iou", type=float, default=None)
    detect.add_argument("--max-detections", type=int, default=None)
    detect.add_argument("--point-dim", type=int, default=4, help=".bin files: float32 values per point")
    detect.add_argument("--json", default=None, help="write the results here (default: stdout)")
    detect.add_argument("--kitti-labels", default=None, help="write KITTI label files here (needs --calib)")
    detect.add_argument("--calib", default=None, help="a KITTI calib file, or a folder of them named as the inputs")
    detect.add_argument("--png", default=None, help="draw a bird's-eye picture of each cloud here")
    detect.set_defaults(run=_detect)

    batch = commands.add_parser(
        "detect-batch", help="detect every cloud of a folder: JSON and KITTI labels per file, resumable, in parallel",
        description="Writes OUT/json/<stem>.json (and OUT/label_2/<stem>.txt with a calibration) per cloud, "
                    "OUT/errors.jsonl and OUT/summary.json. Clouds already done are skipped; a failing cloud is "
                    "recorded and the rest go on (exit code 1 if any failed).")
    batch.add_argument("input_dir", help=f"folder of clouds ({suffixes})")
    batch.add_argument("--out", required=True, help="output folder (also the job's state, for resuming)")
    batch.add_argument("--onnx", default=DEFAULT_ONNX)
    batch.add_argument("--workers", type=int, default=1,
                       help="processes (or Ray actors with --ray), each with its own session")
    batch.add_argument("--threads", type=int, default=None, help="threads per worker (default: cores / workers)")
    batch.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime")
    batch.add_argument("--precision", choices=("f32", "bf16"), default="f32")
    batch.add_argument("--calib", default=None,
                       help="folder of KITTI calib files named as the clouds (default: INPUT_DIR/../calib if present)")
    batch.add_argument("--no-labels", action="store_true", help="JSON only, even where a calib folder is found")
    batch.add_argument("--overwrite", action="store_true", help="detect clouds already done again")
    batch.add_argument("--point-dim", type=int, default=4, help=".bin files: float32 values per point")
    batch.add_argument("--score-threshold", type=float, default=None)
    batch.add_argument("--nms-iou", type=float, default=None)
    batch.add_argument("--max-detections", type=int, default=None)
    batch.add_argument("--ray", action="store_true",
                       help="fan out with Ray Data (the optional extra: pip install 'tadp[ray]')")
    batch.add_argument("--address", default=None,
                       help="with --ray: an existing cluster (auto, HOST:6379, ray://HOST:10001); default: a local "
                       "one. The folders must be visible to every node")
    batch.set_defaults(run=_detect_batch)

    evaluate = commands.add_parser("eval", help="KITTI AP11 / AP40 (bbox, bev, 3d, aos) of prediction label files")
    evaluate.add_argument("--gt", required=True, help="folder with label_2/ (or the label files themselves)")
    evaluate.add_argument("--pred", required=True, help="folder of KITTI label files with scores")
    evaluate.add_argument("--classes", default="Car")
    evaluate.add_argument("--json", default=None)
    evaluate.set_defaults(run=_eval)

    serve = commands.add_parser("serve", help="serve POST /detect over HTTP (settings also from TADP_* env vars)")
    serve.add_argument("--onnx", default=None, help=f"default: {DEFAULT_ONNX} (exported first if missing)")
    serve.add_argument("--host", default=None, help="default 127.0.0.1")
    serve.add_argument("--port", type=int, default=None, help="default 8000")
    serve.add_argument("--threads", type=int, default=None, help="inference threads (default 2)")
    serve.add_argument("--runtime", choices=("onnxruntime", "openvino"), default=None,
                       help="default onnxruntime; openvino needs the extra (pip install 'tadp[openvino]')")
    serve.add_argument("--precision", choices=("f32", "bf16"), default=None,
                       help="default f32; bf16 (AMX) with --runtime openvino")
    serve.add_argument("--debug", action="store_true", help="debug logging, and a traceback for start-up faults")
    scale = serve.add_argument_group("scale-out on Ray Serve (the optional extra: pip install 'tadp[ray]')")
    scale.add_argument("--ray", action="store_true",
                       help="serve from Ray Serve replicas, each with its own session of --threads threads")
    scale.add_argument("--replicas", type=int, default=2, help="model replicas (default 2)")
    scale.add_argument("--min-replicas", type=int, default=None, help="autoscale from this many (with --max-replicas)")
    scale.add_argument("--max-replicas", type=int, default=None, help="autoscale up to this many")
    scale.add_argument("--address", default=None,
                       help="an existing Ray cluster (auto, HOST:6379 or ray://HOST:10001); default: a local one")
    serve.set_defaults(run=_serve)

    bench = commands.add_parser("bench", help="onnxruntime vs PyTorch vs spconv, per stage, on the real frames")
    bench.add_argument("--preset", action="append", default=None,
                       help=f"repeat for several presets side by side (default: {DEFAULT_PRESET})")
    bench.add_argument("--checkpoint", default=None)
    bench.add_argument("--quick", action="store_true", help="smoke mode: tiny preset, two frames, one run")
    bench.add_argument("--threads", type=int, default=2)
    bench.add_argument("--repeat", type=int, default=5)
    bench.add_argument("--requests", type=int, default=10, help="requests per client in the service load test")
    bench.add_argument("--json", default=None)
    bench.add_argument("--markdown", default=None)
    bench.set_defaults(run=_bench)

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

    synth = commands.add_parser("synth", help="write synthetic LiDAR scenes in the KITTI format")
    synth.add_argument("--out", required=True)
    synth.add_argument("--frames", type=int, required=True)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--keep-current", action="store_true",
                       help="leave OUT as it is when it already holds these frames from this generator version "
                            "(its SYNTH.txt says so); otherwise (re)write it, an older version's frames removed")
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
    train.add_argument("--max-steps", type=int, default=None,
                       help="stop and save once this many steps are done in all (resumed runs included)")
    train.add_argument("--val", default=None, help="validation folder (KITTI format): AP after every epoch")
    train.add_argument("--val-frames", type=int, default=0,
                       help="with --val: its first N frames (0: all); without: hold out the last N of --data")
    train.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                       help="bf16: forward under bfloat16 autocast (AMX), float32 weights, losses and optimizer; "
                            "auto: bf16 where the CPU has native bf16 (AMX or AVX-512 BF16), else fp32")
    train.add_argument("--gt-sampling", type=int, default=15,
                       help="paste objects from other training frames up to this many per frame (0: off)")
    train.add_argument("--object-dropout", type=_probability, default=0.0,
                       help="chance per labelled object that its points are thinned by up to half and one of its "
                            "six face pyramids emptied (SE-SSD's shape-aware dropout; 0: off)")
    train.add_argument("--resume", action="store_true", help="continue from OUT/last.safetensors")
    train.set_defaults(run=_train)

    average = commands.add_parser(
        "average-weights", help="interpolate two checkpoints of one preset: (1 - w) x FIRST + w x SECOND")
    average.add_argument("--first", required=True, help=".safetensors checkpoint (e.g. the model fine-tuned from)")
    average.add_argument("--second", required=True,
                         help=".safetensors checkpoint (e.g. the fine-tuned one; its optimizer moments and "
                              "training record go with the result)")
    average.add_argument("--weight", type=_probability, required=True,
                         help="w in [0, 1], the second checkpoint's share")
    average.add_argument("--out", required=True, help="the averaged .safetensors checkpoint")
    average.set_defaults(run=_average_weights)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":  # python -m tadp.cli
    sys.exit(main())
