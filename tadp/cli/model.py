"""The model's commands: ``export``, ``calibrate``, ``parity``, ``info``, ``accuracy`` and ``card``."""

from __future__ import annotations

import argparse

from .common import (DEFAULT_ONNX, DEFAULT_PRESET, OPENPCDET_HELP, add_runtime_options, default_checkpoint,
                     precision_option,
                     default_frame, kitti_frames, model_from_args, write_reports)

__all__ = ["register"]


def _export(args: argparse.Namespace) -> int:
    from tadp.export.files import export_file

    config_path = args.openpcdet_config
    if args.calibration_real is not None:  # checked before the export's minute, not after it
        from pathlib import Path

        if args.precision != "int8":
            raise SystemExit("tadp export: --calibration-real calibrates an int8 file: add --precision int8")
        if not any((Path(args.calibration_real) / "velodyne").glob("*.bin")):
            raise SystemExit(f"tadp export: --calibration-real {args.calibration_real}: no velodyne/*.bin frames "
                             "there (a KITTI-layout folder with velodyne/ and calib/)")
    if config_path is None and args.checkpoint is None:
        args.checkpoint = default_checkpoint(args.preset) or "none"
    checkpoint = args.checkpoint if args.checkpoint not in (None, "none") else None
    model, name = model_from_args(args)
    if checkpoint is None:
        print(f"note: no checkpoint for {name}: exporting a fixed-seed initialisation (NOT TRAINED); "
              f"the file's metadata says so")
    source = {}
    if config_path is not None:
        from tadp.models.openpcdet import openpcdet_source

        source = openpcdet_source(config_path)
    suffix = ".onnx" if args.precision == "f32" else ".int8.onnx"
    out = args.out or f"artifacts/{name}{suffix}"
    reports = export_file(model, out, checkpoint=checkpoint, source=source, precision=args.precision,
                          calibration_frames=args.calibration_frames, calibration_method=args.calibration_method,
                          int8_scope=args.int8_scope, calibration_real=args.calibration_real)
    for report in reports:
        print(report.summary())
    if args.precision == "f32":
        print(f"weights: {reports[0].metadata['tadp.weights']}")
    _operating_threshold(out, args.choose_threshold_on,
                         checkpoint if args.record_in_checkpoint and args.precision == "f32" else None)
    return 0


# export.quantize's CALIBRATION_METHODS, spelled here so that the parser needs no onnx import (test_cli checks).
INT8_CALIBRATION_METHODS = ("minmax", "moving-average", "percentile", "entropy")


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


def _calibrate(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from tadp.export.calibration import RealFold, calibrate
    from tadp.export.threshold import record_in_checkpoint, write_operating_threshold

    folds = []
    for spec in args.fold:
        onnx, sep, frames = spec.partition("=")
        if not sep or not frames:
            raise SystemExit(f"tadp calibrate: --fold wants FILE.onnx=FRAME,FRAME (the frames of --real that "
                             f"file's model was trained without), got {spec!r}")
        folds.append(RealFold(Path(onnx), Path(args.real), tuple(frames.split(","))))
    for path in [Path(args.onnx)] + [f.onnx for f in folds]:
        if not path.is_file():
            raise SystemExit(f"tadp calibrate: no file {path}")
    try:
        record, score_map = calibrate(args.onnx, args.synthetic, folds, synthetic_frames=args.synthetic_frames,
                                      threads=args.threads)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"tadp calibrate: {error}") from None
    write_operating_threshold(args.onnx, record, score_map)
    if args.record_in_checkpoint:
        record_in_checkpoint(args.record_in_checkpoint, record, score_map)
        print(f"recorded in {args.record_in_checkpoint}: later exports of it carry the score map and the threshold")
    write_reports((args.json, json.dumps({"operating_threshold": record, "score_calibration": score_map}, indent=1)))
    print(f"score map: sigmoid({score_map['slope']:.3f} * logit(score) + {score_map['offset']:.3f})")
    synth, real = record["at_value"]["synthetic"], record["at_value"]["real_out_of_fold"]
    print(f"operating threshold {record['value']}: synthetic {synth['found']}/{synth['total']} cars, "
          f"{synth['false_positives']} false positives; real out of fold {real['found']}/{real['total']} cars, "
          f"{real['false_positives']} false positives over {real['frames']} frames")
    for estimate in record["cross_validation"]:
        print(f"  held out {','.join(estimate['held_out'])}: threshold {estimate['threshold']} chosen without them "
              f"finds {estimate['found']}/{estimate['total']} cars there, {estimate['false_positives']} false "
              f"positives, found cars scoring {estimate['found_scores']}")
    return 0


def _parity(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from tadp.core.cloud_formats import read_cloud
    from tadp.export.parity import robustness_clouds, run_parity
    from tadp.runtime.metadata import ModelMetadata
    from tadp.runtime.session import create_session

    frames = args.frames or kitti_frames()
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
        checkpoint = default_checkpoint(meta.preset) if meta.checkpoint_sha256 else None
    report = run_parity(args.onnx, clouds, checkpoint=checkpoint, tolerance=args.tolerance, threads=args.threads,
                        runtime=args.runtime, precision=args.precision)
    print(report.summary())
    write_reports((args.report, report.to_json()))
    return 0 if report.ok else 1


def _info(args: argparse.Namespace) -> int:
    import torch

    from tadp.core.cloud_formats import read_cloud
    from tadp.export.files import with_columns
    from tadp.models.info import sparse_pair_flops, stage_costs

    frame = args.frame or default_frame()
    if frame is None:
        raise SystemExit("tadp info: give --frame FILE.bin (or set TADP_KITTI_DIR to the KITTI folder)")
    torch.set_num_threads(args.threads)
    model, name = model_from_args(args, default_weights=False)
    # A KITTI frame; a model that reads more columns (a timestamp) gets zeros there.
    points = torch.from_numpy(with_columns(read_cloud(frame), model.config.point_features))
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


def _accuracy(args: argparse.Namespace) -> int:
    import json
    import os

    from tadp.bench.accuracy import SplitError, compare_runtimes, to_markdown

    files = {"f32": args.onnx} | ({"int8": args.int8} if args.int8 else {})
    kitti = args.kitti or os.environ.get("TADP_KITTI_DIR") or None
    try:
        report = compare_runtimes(files, args.val, kitti, val_frames=args.val_frames, threads=args.threads)
    except SplitError as error:
        raise SystemExit(f"tadp accuracy: {error}") from None
    markdown = to_markdown(report)
    print(markdown)
    write_reports((args.json, json.dumps(report, indent=1)), (args.markdown, markdown + "\n"))
    return 0


def _card(args: argparse.Namespace) -> int:
    from tadp.bench.pages import CARD_COMMAND, model_card, page_stamp

    import os
    from pathlib import Path

    runs = Path(args.runs)
    kitti = Path(os.environ["TADP_KITTI_DIR"]) if os.environ.get("TADP_KITTI_DIR") else None
    missing = [name for name in ("val-eval.json", "kitti-eval.json", "accuracy.json") if not (runs / name).is_file()]
    if missing:
        raise SystemExit(f"tadp card: {runs} lacks {', '.join(missing)}: run `make card`")
    if kitti is None:
        raise SystemExit("tadp card: needs the real KITTI frames (set TADP_KITTI_DIR)")
    checkpoint = default_checkpoint(args.preset)
    text = model_card(runs, kitti, Path(args.onnx), Path(checkpoint) if checkpoint else None,
                      page_stamp(CARD_COMMAND))
    write_reports((args.out, text))
    print(f"tadp card: wrote {args.out}")
    return 0


def register(commands) -> None:
    export = commands.add_parser("export", help="write the standard-operator ONNX file of a preset")
    export.add_argument("--preset", default=DEFAULT_PRESET)
    export.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml", help=OPENPCDET_HELP)
    export.add_argument("--checkpoint", default=None,
                        help="weights: .safetensors or OpenPCDet .pth (default: checkpoints/<preset>.safetensors "
                             "if present; 'none' for the fixed-seed initialisation)")
    export.add_argument("--out", default=None,
                        help="default: artifacts/<preset or config name>.onnx (.int8.onnx for int8)")
    export.add_argument("--precision", type=precision_option("f32", "int8"), default="f32", metavar="{f32,int8}",
                        help="int8: static QDQ quantization of Conv / ConvTranspose / MatMul, calibrated on "
                             "generated scans; the integer plumbing stays exact")
    export.add_argument("--calibration-frames", type=int, default=32, help="int8: generated calibration scans")
    export.add_argument("--int8-scope", choices=("all", "sparse"), default="all",
                        help="int8: every Conv / ConvTranspose / MatMul but the float-kept ones (default; see "
                             "docs/runtimes.md), or the sparse gather-GEMMs only")
    export.add_argument("--calibration-real", default=None, metavar="DIR",
                        help="int8: real frames (KITTI layout: velodyne/, calib/) added to the calibration scans, "
                             "cropped to the camera view: the adaptation frames, never the test frames")
    export.add_argument("--choose-threshold-on", default=None, metavar="DIR",
                        help="a held-out split (KITTI format; the synthetic validation frames, never the test "
                             "frames): the F1-best score threshold is recorded as the file's operating threshold")
    export.add_argument("--record-in-checkpoint", action="store_true",
                        help="with --choose-threshold-on: also record it in the .safetensors checkpoint")
    export.add_argument("--calibration-method", choices=INT8_CALIBRATION_METHODS, default="entropy",
                        help="int8: how activation ranges come from the frames (default entropy: the "
                             "most accurate of the four, measured; docs/runtimes.md)")
    export.set_defaults(run=_export)

    calibration = commands.add_parser(
        "calibrate", help="fit the score map and choose the operating threshold by cross-validation over real "
                          "frames scored out of fold and a synthetic split; record both and the reliability curve "
                          "in the file")
    calibration.add_argument("--onnx", default=DEFAULT_ONNX, help="the file to calibrate (its metadata is updated)")
    calibration.add_argument("--synthetic", required=True, help="held-out synthetic split (KITTI format)")
    calibration.add_argument("--synthetic-frames", type=int, default=None, help="its first N frames (default: all)")
    calibration.add_argument("--real", required=True, help="real labelled frames (KITTI format; never the test set)")
    calibration.add_argument("--fold", action="append", required=True, metavar="FILE.onnx=FRAME,FRAME",
                             help="a file whose model was trained without these frames of --real (repeat per fold)")
    calibration.add_argument("--record-in-checkpoint", default=None, metavar="CHECKPOINT",
                             help="also record the threshold in this .safetensors checkpoint")
    calibration.add_argument("--threads", type=int, default=2)
    calibration.add_argument("--json", default=None, help="write the record here")
    calibration.set_defaults(run=_calibrate)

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
    add_runtime_options(parity, precision_help="bf16: with --runtime openvino")
    parity.add_argument("--threads", type=int, default=2)
    parity.add_argument("--report", default=None, help="write the JSON report here")
    parity.set_defaults(run=_parity)

    info = commands.add_parser("info", help="parameters and FLOPs per stage of a preset, on a real frame")
    info.add_argument("--preset", default=DEFAULT_PRESET,
                      help=f"default {DEFAULT_PRESET}, as every command (before 0.2: tadp_kitti_car, the paper's)")
    info.add_argument("--openpcdet-config", default=None, metavar="CFG.yaml", help=OPENPCDET_HELP)
    info.add_argument("--checkpoint", default=None, help=".safetensors or OpenPCDet .pth (weights only)")
    info.add_argument("--frame", default=None, help="KITTI .bin (default: 000008 under $TADP_KITTI_DIR)")
    info.add_argument("--threads", type=int, default=2)
    info.set_defaults(run=_info)

    accuracy = commands.add_parser(
        "accuracy", help="every runtime x precision against float32 onnxruntime: boxes matched, AP40, real recall")
    accuracy.add_argument("--onnx", default=DEFAULT_ONNX, help="the float32 file (the reference)")
    accuracy.add_argument("--int8", default=None, help="its int8 file (tadp export --precision int8)")
    accuracy.add_argument("--val", required=True, action="append", metavar="DIR",
                          help="held-out synthetic split (KITTI format); repeat it for further splits of disjoint "
                               "seeds: the first gets every figure, and each its AP40, with their mean and pooled")
    accuracy.add_argument("--val-frames", type=int, default=None, help="the first N frames of each (default: all)")
    accuracy.add_argument("--kitti", default=None, help="real frames for the recall (default: $TADP_KITTI_DIR)")
    accuracy.add_argument("--threads", type=int, default=2)
    accuracy.add_argument("--json", default=None)
    accuracy.add_argument("--markdown", default=None)
    accuracy.set_defaults(run=_accuracy)

    card = commands.add_parser(
        "card", help="write the model card (docs/model-card.md) from make card's outputs, stamped with the commit "
                     "and the machine")
    card.add_argument("--runs", default="runs/card", help="make card's outputs: val-eval.json, kitti-eval.json, "
                                                          "accuracy.json")
    card.add_argument("--onnx", default=DEFAULT_ONNX)
    card.add_argument("--preset", default=DEFAULT_PRESET, help="whose checkpoint's training record to cite")
    card.add_argument("--out", default="docs/model-card.md")
    card.set_defaults(run=_card)
