"""Detection commands: ``detect`` (files in, JSON, KITTI labels and bird's-eye pictures out), ``detect-batch`` (a
folder, resumable, over a local process pool or Ray Data: :mod:`tadp.runtime.batch`) and ``eval`` (KITTI AP).

Both backends of ``detect`` run through the one pipeline of :mod:`tadp.core.pipeline`; the torch backend (the
reference on a user's own clouds) is imported only when asked for, and uses the same default weights as
``tadp export``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from functools import partial
from pathlib import Path

from .common import DEFAULT_ONNX, DEFAULT_PRESET, add_runtime_options, write_reports

__all__ = ["register"]


def _pipeline(args):
    if args.backend == "torch":
        from tadp.models.backend import torch_pipeline

        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        config = getattr(args, "openpcdet_config", None)
        if config is not None:
            from tadp.models.build import CheckpointError
            from tadp.models.openpcdet import OpenPCDetConfigError

            try:
                return (torch_pipeline(args.preset, args.checkpoint, openpcdet_config=config),
                        f"torch:{Path(config).name}")
            except (OpenPCDetConfigError, CheckpointError) as error:
                raise SystemExit(f"tadp detect: {error}") from None
        return torch_pipeline(args.preset, args.checkpoint), f"torch:{args.preset}"
    from tadp.runtime.detector import Detector

    if not Path(args.onnx).exists():
        raise SystemExit(f"tadp detect: {args.onnx} does not exist; run `make export` or pass --onnx")
    try:
        detector = Detector(args.onnx, threads=args.threads, runtime=args.runtime, precision=args.precision)
    except (ImportError, ValueError) as error:  # openvino not installed; a precision the runtime lacks
        raise SystemExit(f"tadp detect: {error}") from error
    return detector, str(args.onnx)


def _calibration(calib_path: str | None, cloud: str):
    from tadp.core.kitti import Calibration

    if calib_path is None:
        raise SystemExit("tadp detect: --kitti-labels needs --calib (a KITTI calib file, or a folder of them)")
    calib = Path(calib_path)
    return Calibration.from_file(calib / f"{Path(cloud).stem}.txt" if calib.is_dir() else calib)


def _open_recording(args):
    if not getattr(args, "rerun", None):
        return None
    from tadp.runtime.recording import RerunRecording

    try:
        return RerunRecording(args.rerun, colour_by=args.colour_by)
    except ImportError as error:
        raise SystemExit(f"tadp: --rerun: {error}") from None


def _ground_truth(args, cloud: str | Path, calib: str | None = None):
    """The labelled boxes of ``cloud`` (``--labels DIR/<stem>.txt``, in LiDAR coordinates through ``--calib``),
    or None where it has no label file."""
    from tadp.core.kitti import ground_truth_boxes

    label = Path(args.labels) / f"{Path(cloud).stem}.txt"
    if not label.is_file():
        return None
    calib = calib or args.calib
    if calib is None:
        raise SystemExit("tadp: --labels needs --calib (KITTI labels are in the camera frame)")
    return ground_truth_boxes(label, _calibration(calib, cloud))


def _detect(args: argparse.Namespace) -> int:
    from tadp.core.cloud_formats import read_cloud

    pipeline, model_name = _pipeline(args)
    files = args.files
    iterator = files
    if len(files) > 1 and sys.stderr.isatty():
        from tqdm import tqdm

        iterator = tqdm(files, desc="detect", unit="cloud")
    extra = tuple(getattr(pipeline.backend, "point_columns", ())[4:])  # read after x, y, z, intensity
    results = []
    recording = _open_recording(args)
    for path in iterator:
        points = read_cloud(path, point_dim=args.point_dim, extra_columns=extra)
        result = pipeline.detect(points, args.score_threshold, args.nms_iou, args.max_detections)
        results.append({"file": str(path), "num_points": result.num_points,
                        "num_points_dropped": result.num_points_dropped,
                        "boxes": [b.as_dict() for b in result.boxes]})
        if args.kitti_labels:
            out = Path(args.kitti_labels)
            out.mkdir(parents=True, exist_ok=True)
            (out / f"{Path(path).stem}.txt").write_text(result.kitti_labels(_calibration(args.calib, path)))
        truth = _ground_truth(args, path) if args.labels else None
        if args.png:
            from tadp.core.pictures import draw_bev

            out = Path(args.png)
            out.mkdir(parents=True, exist_ok=True)
            draw_bev(points, result.boxes, out / f"{Path(path).stem}.png", ground_truth=truth,
                     title=Path(path).name)
        if recording is not None:
            recording.log_frame(points, [b.as_dict() for b in result.boxes], truth)
    if recording is not None:
        recording.close()
    from tadp.core.pipeline import BOX_SCHEMA

    text = json.dumps({"box_schema": BOX_SCHEMA, "model": model_name, "backend": pipeline.backend.name,
                       "weights": pipeline.backend.weights,
                       "precision": getattr(pipeline.backend, "precision", "f32"),
                       "results": results}, indent=2)
    if args.json:
        write_reports((args.json, text))
    else:
        print(text)
    return 0


def _detect_batch(args: argparse.Namespace) -> int:
    from tadp.runtime.bags import is_bag
    from tadp.runtime.batch import BatchOptions, LocalRunner, detect_batch

    if not Path(args.onnx).exists():
        raise SystemExit(f"tadp detect-batch: {args.onnx} does not exist; run `make export` or pass --onnx")
    if is_bag(args.input_dir):
        return _detect_bag(args)
    if args.topic is not None:
        raise SystemExit(f"tadp detect-batch: --topic is for ROS bags; {args.input_dir} is not one")
    if not Path(args.input_dir).is_dir():
        raise SystemExit(f"tadp detect-batch: {args.input_dir} is not a folder")
    if args.address and not args.ray:
        raise SystemExit("tadp detect-batch: --address needs --ray")
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError as error:
            raise SystemExit(f"tadp detect-batch: --ray needs Ray Data: pip install 'tadp[ray]' ({error})") from None
    workers = args.workers
    threads = args.threads or max(1, (os.cpu_count() or 1) // workers)
    calib = args.calib
    if calib is None and not args.no_labels:
        beside = Path(args.input_dir).resolve().parent / "calib"  # KITTI's layout: velodyne/ beside calib/
        calib = str(beside) if beside.is_dir() else None
    options = BatchOptions(model_path=str(args.onnx), threads=threads, runtime=args.runtime,
                           precision=args.precision, point_dim=args.point_dim,
                           calib_dir=None if args.no_labels else calib, score_threshold=args.score_threshold,
                           nms_iou=args.nms_iou, max_detections=args.max_detections)
    try:  # refuse a bad model here, in one line, not once per worker
        from tadp.runtime.detector import Detector

        Detector(options.model_path, threads=1, runtime=options.runtime, precision=options.precision)
    except Exception as error:  # the contract's, onnxruntime's and OpenVINO's own errors alike
        first_line = (str(error).strip().splitlines() or [""])[0][:300]
        raise SystemExit(f"tadp detect-batch: cannot load {args.onnx} ({type(error).__name__}: {first_line})") \
            from None
    progress = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        progress = partial(tqdm, desc="detect-batch", unit="cloud")
    try:
        if args.ray:
            from tadp.runtime.ray_batch import RayDataRunner

            runner = RayDataRunner(workers, args.address)
        else:
            runner = LocalRunner(workers)
        summary = detect_batch(args.input_dir, args.out, options, runner, overwrite=args.overwrite,
                               progress=progress)
    except (NotADirectoryError, ValueError) as error:
        raise SystemExit(f"tadp detect-batch: {error}") from None
    report = summary.as_dict()
    report["labels"] = options.calib_dir is not None
    if args.rerun:
        report["rerun"] = _record_folder(args, options, calib)
    print(json.dumps(report, indent=1))
    return 1 if summary.failed else 0


def _record_folder(args, options, calib: str | None) -> str:
    """The Rerun recording of a finished folder: each cloud done, read again, with its JSON's boxes."""
    from tadp.core.cloud_formats import read_cloud
    from tadp.runtime.batch import cloud_files

    recording = _open_recording(args)
    with recording:
        for sequence, path in enumerate(cloud_files(args.input_dir)):
            record = Path(args.out) / "json" / f"{path.stem}.json"
            if record.is_file():
                points = read_cloud(path, point_dim=options.point_dim)
                recording.log_frame(points, json.loads(record.read_text())["boxes"],
                                    _ground_truth(args, path, calib) if args.labels else None, sequence=sequence)
    return str(args.rerun)


def _detect_bag(args: argparse.Namespace) -> int:
    """``detect-batch`` over a ROS bag (:mod:`tadp.runtime.bag_batch`)."""
    from tadp.runtime.bag_batch import detect_bag
    from tadp.runtime.bags import BagError
    from tadp.runtime.batch import BatchOptions

    if args.topic is None:
        raise SystemExit(f"tadp detect-batch: {args.input_dir} is a ROS bag: name its PointCloud2 topic with --topic")
    if args.ray or args.workers != 1:
        raise SystemExit("tadp detect-batch: a bag is read in order by one process (--threads sets its threads); "
                         "--ray and --workers are for folders")
    if args.labels:
        raise SystemExit("tadp detect-batch: --labels is for folders of KITTI clouds, not bags")
    try:
        scale = args.intensity_scale if args.intensity_scale == "auto" else float(args.intensity_scale)
    except ValueError:
        raise SystemExit(f"tadp detect-batch: --intensity-scale is auto or a number, not {args.intensity_scale!r}") \
            from None
    options = BatchOptions(model_path=str(args.onnx), threads=args.threads or (os.cpu_count() or 1),
                           runtime=args.runtime, precision=args.precision, score_threshold=args.score_threshold,
                           nms_iou=args.nms_iou, max_detections=args.max_detections)
    recording = _open_recording(args)
    on_frame = None
    if recording is not None:
        on_frame = lambda index, time_ns, points, boxes: recording.log_frame(  # noqa: E731
            points, boxes, sequence=index, time_ns=time_ns)
    progress = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        progress = partial(tqdm, desc="detect-batch", unit="message")
    try:
        summary = detect_bag(args.input_dir, args.out, options, args.topic, scale, overwrite=args.overwrite,
                             progress=progress, on_frame=on_frame)
    except (BagError, ImportError) as error:
        raise SystemExit(f"tadp detect-batch: {error}") from None
    finally:
        if recording is not None:
            recording.close()
    report = json.loads((Path(args.out) / "summary.json").read_text())
    if recording is not None:
        report["rerun"] = str(args.rerun)
    print(json.dumps(report, indent=1))
    return 1 if summary.failed else 0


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
    results["frames"] = frames  # what recall_summary's cars[].frame counts
    print(f"{summary['class']}: {summary['found']} of {summary['total']} labelled boxes found at BEV IoU >= "
          f"{summary['min_iou']}; {summary['false_positives']} false positives")
    write_reports((args.json, json.dumps(results, indent=2)))
    return 0


def _add_picture_options(parser, png: bool = True) -> None:
    parser.add_argument("--rerun", default=None, metavar="OUT.rrd",
                        help="write a Rerun recording: points, detections and labelled boxes, a step per cloud "
                             "(pip install 'tadp[rerun]')")
    parser.add_argument("--colour-by", choices=["height", "intensity"], default="height",
                        help="--rerun: point colours")
    parser.add_argument("--labels", default=None, metavar="DIR",
                        help="KITTI label_2 files named as the clouds: ground truth in the "
                             + ("picture and " if png else "") + "recording (needs --calib)")


def register(commands) -> None:
    from tadp.core.cloud_formats import FORMATS
    from tadp.core.cloud_formats import suffixes as format_suffixes

    suffixes = ", ".join(format_suffixes())

    detect = commands.add_parser("detect", help=f"detect objects in point clouds ({suffixes})")
    detect.add_argument("files", nargs="+", help="; ".join(f"{', '.join(f.suffixes)}: {f.doc}" for f in FORMATS))
    detect.add_argument("--onnx", default=DEFAULT_ONNX)
    detect.add_argument("--backend", choices=["onnx", "torch"], default="onnx")
    add_runtime_options(detect,
                        runtime_help="onnx backend: the runtime (openvino needs the extra: pip install 'tadp[openvino]')",
                        precision_help="onnx backend: floating-point arithmetic; bf16 (AMX) with --runtime openvino")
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
    _add_picture_options(detect)
    detect.set_defaults(run=_detect)


    batch = commands.add_parser(
        "detect-batch", help="detect every cloud of a folder or every PointCloud2 of a ROS bag: JSON (and KITTI "
                             "labels or an output bag) per cloud, resumable",
        description="A folder: writes OUT/json/<stem>.json (and OUT/label_2/<stem>.txt with a calibration) per "
                    "cloud. A ROS 2 bag folder (sqlite3 or MCAP) or a ROS 1 .bag with --topic: OUT/json/<index>.json "
                    "per message and the detections as a bag of the same kind (OUT/detections or "
                    "OUT/detections.bag: visualization_msgs/MarkerArray on /tadp/markers, "
                    "vision_msgs/Detection3DArray on /tadp/detections). Both write OUT/errors.jsonl and "
                    "OUT/summary.json. What is done already is skipped; a failing cloud or message is recorded "
                    "and the rest go on (exit code 1 if any failed).")
    batch.add_argument("input_dir", metavar="INPUT",
                       help=f"folder of clouds ({suffixes}), ROS 2 bag folder, or ROS 1 .bag file")
    batch.add_argument("--topic", default=None, help="a bag's sensor_msgs/PointCloud2 topic, e.g. /points")
    batch.add_argument("--intensity-scale", default="auto", metavar="auto|FACTOR",
                       help="a bag's intensity -> the model's reflectance (0-1): auto divides integer fields by "
                            "their type's maximum and float fields above 1 by 255 (or 65535); a number multiplies")
    batch.add_argument("--out", required=True, help="output folder (also the job's state, for resuming)")
    batch.add_argument("--onnx", default=DEFAULT_ONNX)
    batch.add_argument("--workers", type=int, default=1,
                       help="processes (or Ray actors with --ray), each with its own session")
    batch.add_argument("--threads", type=int, default=None, help="threads per worker (default: cores / workers)")
    add_runtime_options(batch)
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
    _add_picture_options(batch, png=False)
    batch.set_defaults(run=_detect_batch)


    evaluate = commands.add_parser("eval", help="KITTI AP11 / AP40 (bbox, bev, 3d, aos) of prediction label files")
    evaluate.add_argument("--gt", required=True, help="folder with label_2/ (or the label files themselves)")
    evaluate.add_argument("--pred", required=True, help="folder of KITTI label files with scores")
    evaluate.add_argument("--classes", default="Car")
    evaluate.add_argument("--json", default=None)
    evaluate.set_defaults(run=_eval)
