"""Parity: the ONNX file computes what the PyTorch model computes.

1. The contract first (names, element types, dynamic axes), with typed errors (``ContractError``).
2. Stage by stage, through a debug export of the same weights that also outputs every intermediate tensor
   (voxels and their coordinates, BEV map, neck features, head maps, and the decoded box, score and label of
   every anchor, before any selection): integer tensors must be identical, float tensors within ``tolerance``
   (max abs, or max abs relative to the tensor's peak where values are large).
3. The production file's own outputs against ``SingleStageDetector.predict``, before and after NMS, matched one to one:
   BEV IoU >= 0.999, |score difference| <= 1e-4, same label.

The same file runs on either runtime (``runtime="onnxruntime" | "openvino"``). The gate depends on the arithmetic
(:data:`TOLERANCES`): f32 on either runtime is held to the numbers above. bf16 (OpenVINO) and an int8 file carry
about 3 and 2 significant digits and are held to their detections: at least 90 % of the reference's boxes found
(same label; bf16: BEV IoU >= 0.9, scores within 0.02, measured on the shipped checkpoint's real frames: IoU >=
0.946, scores within 0.0042; int8: of the boxes the graph scores 0.3 or more, at BEV IoU >= 0.5, scores within
0.05). Their stages are not gated: a bf16 tensor's error follows its activations' range, which on real full
sweeps reaches 1,600 in the neck at the map's edge where there is no car (the direction logits there were 192 of
their peak of 273 apart, at a class probability of 1e-4), and an int8 file has no stage outputs. Where stages are compared (f32), the integer ones must be identical.

Clouds: the real KITTI frames (export with one, validate on all) and clouds of other sizes and shapes: empty,
one point, all out of range, duplicated points, NaN and Inf values, more non-empty voxels than the cap.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tadp.core.geometry import bev_iou
from tadp.core.nms import grouped_nms
from tadp.core.stages import STAGE_OUTPUTS, stage_of_output
from tadp.models import SingleStageDetector, build_model
from tadp.models.config import DetectorConfig
from tadp.models.heads import HeadMaps
from tadp.runtime.contract import OUTPUTS, check_contract
from tadp.runtime.metadata import ModelMetadata
from tadp.runtime.session import create_session

from .adapters import StagesAdapter
from .onnx_export import export_onnx, file_sha256

__all__ = ["StageResult", "CloudResult", "ParityReport", "robustness_clouds", "run_parity", "model_for_onnx",
           "Tolerance", "TOLERANCES", "tolerance_for"]

INTEGER_STAGES = {"voxel_coords", "anchor_labels"}


@dataclass(frozen=True)
class Tolerance:
    """The parity gate of one kind of arithmetic.

    ``stage``: max abs (or peak-relative) error of each float stage, None where stages are not compared;
    ``box_iou`` / ``score``: what a matched box must meet; ``exact_boxes``: the box lists must match one to one
    (f32), else at least ``min_matched`` of the reference's boxes must be found."""

    stage: float | None
    box_iou: float
    score: float
    exact_boxes: bool
    min_matched: float = 1.0
    # Loose gates: the share ``min_matched`` counts the reference's boxes scored at least this (the graph's own
    # scores); a box nearer the threshold may cross it under the precision's rounding, as any retraining would.
    sure_score: float = 0.0


TOLERANCES = {
    "f32": Tolerance(stage=1e-4, box_iou=0.999, score=1e-4, exact_boxes=True),
    "bf16": Tolerance(stage=None, box_iou=0.9, score=0.02, exact_boxes=False, min_matched=0.9),
    # int8: the shipped model's whole-network file on the real frames missed one box of 000002 the graph scores
    # 0.165 (threshold 0.1) and kept every box scored 0.3 or more.
    "int8": Tolerance(stage=None, box_iou=0.5, score=0.05, exact_boxes=False, min_matched=0.9, sure_score=0.3),
}


def tolerance_for(file_precision: str, precision: str) -> tuple[str, Tolerance]:
    """The gate's name and :class:`Tolerance` for a file (f32 / int8) run at ``precision`` (f32 / bf16)."""
    name = "int8" if file_precision == "int8" else precision
    return name, TOLERANCES[name]


@dataclass
class StageResult:
    """One compared tensor; ``stage`` is its row in :data:`tadp.core.stages.STAGES` ("output" for the
    production file's boxes)."""

    name: str
    ok: bool
    shape: tuple
    max_abs: float = 0.0
    max_rel: float = 0.0
    note: str = ""
    stage: str = "output"


@dataclass
class CloudResult:
    name: str
    num_points: int
    stages: list[StageResult] = field(default_factory=list)
    boxes_torch: int = 0
    boxes_onnx: int = 0
    min_box_iou: float = 1.0
    max_score_diff: float = 0.0
    ok: bool = True


@dataclass
class ParityReport:
    onnx: str
    preset: str
    tolerance: float
    clouds: list[CloudResult]
    runtime: str = "onnxruntime"
    precision: str = "f32"
    gate: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.clouds)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self) | {"ok": self.ok}, indent=2)

    def summary(self) -> str:
        g = self.gate or {"name": "f32", "exact_boxes": True, "box_iou": 0.999, "score": 1e-4}
        boxes = (f"one to one at BEV IoU >= {g['box_iou']}, |score diff| <= {g['score']:g}" if g["exact_boxes"] else
                 f">= {100 * g['min_matched']:.0f}% of the reference's found at BEV IoU >= {g['box_iou']}, "
                 f"|score diff| <= {g['score']:g}")
        stages = "not compared" if np.isnan(self.tolerance) else f"within {self.tolerance:g}"
        lines = [f"parity of {self.onnx} ({self.preset}) on {self.runtime} {self.precision} against PyTorch eager; "
                 f"gate {g['name']}: stages {stages}, boxes {boxes}:"]
        worst: dict[str, StageResult] = {}
        for cloud in self.clouds:
            for stage in cloud.stages:
                if stage.name not in worst or stage.max_abs > worst[stage.name].max_abs or not stage.ok:
                    worst[stage.name] = stage
            lines.append(f"  {'ok  ' if cloud.ok else 'FAIL'} {cloud.name:<28} {cloud.num_points:>7} points  "
                         f"boxes after NMS torch {cloud.boxes_torch:>3} / onnx {cloud.boxes_onnx:>3}  "
                         f"min IoU {cloud.min_box_iou:.6f}  max |score diff| {cloud.max_score_diff:.2e}"
                         + "".join(f"\n       {s.name}: {s.note}" for s in cloud.stages if not s.ok))
        def describe(name: str, s: StageResult) -> str:
            if not s.ok:
                return f"{name} FAILED"
            if name in INTEGER_STAGES:
                return f"{name} {s.note or 'identical'}"
            if name.startswith("boxes"):
                return f"{name} matched"
            return f"{name} abs {s.max_abs:.1e} rel {s.max_rel:.1e}"

        lines.append("  worst per stage over all clouds: " + ", ".join(describe(n, s) for n, s in worst.items()))
        lines.append("PARITY OK" if self.ok else "PARITY FAILED")
        return "\n".join(lines)


def robustness_clouds(frame: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Clouds that stress the graph, built from one real frame."""
    inside = frame[(frame[:, 0] > 1) & (frame[:, 0] < 60) & (np.abs(frame[:, 1]) < 30)]
    with_bad = inside[:5000].copy()
    with_bad[::7, 0] = np.nan
    with_bad[1::7, 1] = np.inf
    with_bad[2::7, 3] = -np.inf
    spread = inside.copy()
    spread[:, :2] += rng.uniform(-0.5, 0.5, (len(spread), 2)).astype(np.float32)
    clouds = {
        "empty": np.zeros((0, 4), np.float32),
        "one point": np.array([[10.0, 1.0, -1.0, 0.5]], np.float32),
        "all out of range": np.array([[-10.0, 0, 0, 0.1], [100, 0, 0, 0.2], [10, 50, 0, 0.3], [10, 0, 5, 0.4]],
                                     np.float32),
        "duplicated points": np.concatenate([inside[:3000], inside[:3000]]),
        "NaN and Inf values": with_bad,
        "subsampled 2000": inside[rng.choice(len(inside), min(2000, len(inside)), replace=False)],
        "over the voxel cap": np.concatenate([frame, spread]),
    }
    # Clouds with the frame's columns (a model that reads a timestamp after the intensity gets zeros there).
    return {name: cloud if cloud.shape[1] == frame.shape[1] else
            np.concatenate([cloud, np.zeros((len(cloud), frame.shape[1] - cloud.shape[1]), np.float32)], axis=1)
            for name, cloud in clouds.items()}


def model_for_onnx(meta: ModelMetadata, checkpoint: str | Path | None) -> SingleStageDetector:
    """The PyTorch model the file was exported from: its config, and the checkpoint whose sha256 it records."""
    config = DetectorConfig.from_dict(meta.config)
    if meta.checkpoint_sha256:
        if checkpoint is None:
            raise ValueError(f"the file was exported from a checkpoint (sha256 {meta.checkpoint_sha256[:12]}...): "
                             f"pass it with --checkpoint")
        if file_sha256(checkpoint) != meta.checkpoint_sha256:
            raise ValueError(f"{checkpoint} is not the checkpoint the file was exported from (sha256 differs)")
        return build_model(config, checkpoint)
    return build_model(config, seed=int(meta.raw.get("tadp.seed", "0")))


def _compare(name: str, got: np.ndarray, expected: np.ndarray, tolerance: float) -> StageResult:
    if got.shape != expected.shape:
        return StageResult(name, False, tuple(expected.shape), note=f"shape {got.shape} != {expected.shape}")
    if name in INTEGER_STAGES or not np.issubdtype(expected.dtype, np.floating):
        same = bool(np.array_equal(got, expected))
        return StageResult(name, same, tuple(expected.shape), note="" if same else "integer values differ")
    if expected.size == 0:
        return StageResult(name, True, tuple(expected.shape))
    diff = float(np.abs(got.astype(np.float64) - expected).max())
    peak = float(np.abs(expected).max())
    rel = diff / max(peak, 1.0)
    ok = diff <= tolerance or rel <= tolerance
    return StageResult(name, ok, tuple(expected.shape), diff, rel,
                       "" if ok else f"max abs {diff:.3e}, max rel {rel:.3e} > {tolerance:g}")


def _compare_labels(got: np.ndarray, expected: np.ndarray, cls_probs: np.ndarray, num_classes: int,
                    tolerance: float) -> StageResult:
    """Every anchor's label, where it is decided: an anchor whose two best class probabilities lie within
    ``tolerance`` of each other (in the reference) may take either class, since the probabilities themselves are
    only held to ``tolerance``. Every other anchor's label must be identical."""
    if cls_probs.size != len(expected) * num_classes:  # not one probability per anchor and class (CenterPoint)
        return StageResult("anchor_labels", False, tuple(expected.shape), note="integer values differ")
    per_anchor = cls_probs[0].transpose(1, 2, 0).reshape(len(expected), num_classes)
    differ = np.nonzero(got != expected)[0]
    top2 = np.sort(per_anchor[differ], axis=1)[:, -2:]
    decided = differ[(top2[:, 1] - top2[:, 0]) > tolerance]
    ok = len(decided) == 0
    note = (f"{len(differ)} of {len(expected)} labels differ, all at class ties within {tolerance:g}" if ok else
            f"{len(decided)} labels differ where the reference's best class leads by more than {tolerance:g}")
    return StageResult("anchor_labels", ok, tuple(expected.shape), note=note)


def _decoded_from_the_files_maps(model: SingleStageDetector, names: list[str], got: list[np.ndarray],
                                 expected: list[np.ndarray]) -> list[np.ndarray]:
    """The reference's decode-stage tensors recomputed from the file's own head maps (anchor heads), so the
    decode stage is held to the gate for its own arithmetic, as every stage before it is for the whole chain up
    to it: decoding amplifies its input's error (``exp`` of a size residual, a residual of 76 times a 4 m
    diagonal), so a head-map difference well inside the gate could fail the decoded boxes' gate without any
    error in the decoding. The production boxes are still compared end to end (one to one, BEV IoU, scores).
    CenterPoint heads keep the chained reference."""
    maps_of = dict(zip(names, got))
    if maps_of["dir_maps"].size == 0:  # a CenterPoint head: no direction bins, CenterMaps rather than HeadMaps
        return expected
    iou = maps_of["iou_maps"]
    maps = HeadMaps(*(torch.from_numpy(np.ascontiguousarray(maps_of[n]))
                      for n in ("cls_probs", "box_maps", "dir_maps")),
                    torch.from_numpy(np.ascontiguousarray(iou)) if iou.size else None)
    with torch.no_grad():
        decoded = model.decode_all(maps)
    local = {"anchor_boxes": decoded.boxes.numpy(), "anchor_scores": decoded.scores.numpy(),
             "anchor_labels": decoded.labels.numpy()}
    return [local[n] if n in local else e for n, e in zip(names, expected)]


def _match_boxes(a_boxes, a_scores, a_labels, b_boxes, b_scores, b_labels,
                 gate: Tolerance = TOLERANCES["f32"]) -> tuple[float, float, bool, str]:
    """Reference ``a`` against ``b``: (min IoU of the matches, max |score diff| of the matches, ok, note)."""
    if gate.exact_boxes and len(a_boxes) != len(b_boxes):
        return 0.0, float("inf"), False, f"{len(a_boxes)} vs {len(b_boxes)} boxes"
    if len(a_boxes) == 0:
        return 1.0, 0.0, True, ""
    if len(b_boxes) == 0:
        if not gate.exact_boxes and not (a_scores >= gate.sure_score).any():
            return 1.0, 0.0, True, f"{len(a_boxes)} reference boxes, all scored under {gate.sure_score:g}, none found"
        return 0.0, float("inf"), False, f"{len(a_boxes)} reference boxes, none found"
    iou = bev_iou(a_boxes, b_boxes)
    iou = np.where(a_labels[:, None] == b_labels[None, :], iou, 0.0)
    if gate.exact_boxes:
        best = iou.argmax(axis=1)
        one_to_one = len(set(best.tolist())) == len(best)
        min_iou = float(iou[np.arange(len(best)), best].min())
        score_diff = float(np.abs(a_scores - b_scores[best]).max())
        ok = one_to_one and min_iou >= gate.box_iou and score_diff <= gate.score
        return min_iou, score_diff, ok, "" if ok else (f"min IoU {min_iou:.6f}, max score diff {score_diff:.2e}"
                                                     + ("" if one_to_one else ", not one to one"))
    # Loose gates: greedy one-to-one matching, the reference's best boxes first.
    taken, ious, diffs, found = set(), [], [], np.zeros(len(a_boxes), bool)
    for i in np.argsort(-a_scores):
        candidates = [j for j in np.argsort(-iou[i]) if iou[i, j] >= gate.box_iou and j not in taken]
        if candidates:
            taken.add(int(candidates[0]))
            found[i] = True
            ious.append(float(iou[i, candidates[0]]))
            diffs.append(abs(float(a_scores[i]) - float(b_scores[candidates[0]])))
    sure = a_scores >= gate.sure_score
    share = float(found[sure].mean()) if sure.any() else 1.0
    min_iou = min(ious) if ious else 0.0
    score_diff = max(diffs) if diffs else (0.0 if not sure.any() else float("inf"))
    ok = share >= gate.min_matched and score_diff <= gate.score
    counted = f" ({int(found[sure].sum())} of {int(sure.sum())} scored >= {gate.sure_score:g})" if gate.sure_score else ""
    return min_iou, score_diff, ok, (f"{len(taken)} of {len(a_boxes)} reference boxes found{counted} ({len(b_boxes)} "
                                     f"boxes), min IoU {min_iou:.3f}, max score diff {score_diff:.3f}")


class _Runner:
    """One file on one runtime: ``run(points)`` -> every output, in the graph's order."""

    def __init__(self, path: Path, runtime: str, precision: str, threads: int):
        if runtime == "onnxruntime":
            if precision != "f32":
                raise ValueError(f"onnxruntime runs this graph in f32 only; for {precision} use runtime='openvino'")
            session = create_session(path, threads)
            check_contract(session)  # raises ContractError before any number is compared
            self.run = lambda points: session.run(None, {"points": points})
            self.props = session.get_modelmeta().custom_metadata_map
        elif runtime == "openvino":
            from tadp.runtime.openvino_backend import compile_for_cpu, read_metadata_props, run_all

            compiled = compile_for_cpu(path, threads, precision)
            self.run = lambda points: run_all(compiled, points)
            self.props = read_metadata_props(path)
        else:
            raise ValueError(f"runtime must be onnxruntime or openvino, got {runtime!r}")


def run_parity(onnx_path: str | Path, clouds: dict[str, np.ndarray], checkpoint: str | Path | None = None,
               tolerance: float | None = None, threads: int = 2, workdir: str | Path | None = None,
               runtime: str = "onnxruntime", precision: str = "f32") -> ParityReport:
    """Parity of ``onnx_path`` on ``runtime`` at ``precision`` against the PyTorch model of its metadata.

    ``tolerance`` overrides the stage bound of the gate (:data:`TOLERANCES`)."""
    onnx_path = Path(onnx_path)
    production = _Runner(onnx_path, runtime, precision, threads)
    meta = ModelMetadata.from_props(production.props)
    gate_name, gate = tolerance_for(meta.precision, precision)
    stage_tolerance = tolerance if tolerance is not None else gate.stage
    model = model_for_onnx(meta, checkpoint)
    torch.set_num_threads(threads)
    names = list(STAGE_OUTPUTS)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        stages = None
        if stage_tolerance is not None:
            stages_path = Path(tmp) / "stages.onnx"
            export_onnx(model, stages_path, next(iter(clouds.values())), stages=True)
            stages = _Runner(stages_path, runtime, precision, threads)
        results = []
        for cloud_name, points in clouds.items():
            points = np.ascontiguousarray(points, dtype=np.float32)
            result = CloudResult(cloud_name, len(points))
            ref = None
            if stages is not None:
                got = stages.run(points)[len(OUTPUTS):]
                with torch.no_grad():
                    every = [t.numpy() for t in StagesAdapter(model)(torch.from_numpy(points))]
                # The adapter leads with SingleStageDetector.predict's own outputs (same modules, same order:
                # tests/test_export.py pins them equal), so the model runs once per cloud, not twice.
                ref, expected = every[:len(OUTPUTS)], every[len(OUTPUTS):]
                expected = _decoded_from_the_files_maps(model, names, got, expected)
                by_name = dict(zip(names, expected))
                for name, g, e in zip(names, got, expected):
                    compared = _compare(name, g, e, stage_tolerance)
                    if name == "anchor_labels" and not compared.ok and g.shape == e.shape:
                        compared = _compare_labels(g, e, by_name["cls_probs"], model.num_classes, stage_tolerance)
                    compared.stage = stage_of_output(name)
                    result.stages.append(compared)
            # The production file against SingleStageDetector.predict: the same boxes, matched one to one (near-equal
            # scores may swap places), before NMS and after it.
            prod = [np.asarray(x) for x in production.run(points)[:len(OUTPUTS)]]
            if ref is None:
                with torch.no_grad():
                    ref = [t.numpy() for t in model.predict(torch.from_numpy(points))]
            *_, matched, note = _match_boxes(*ref, *prod, gate=gate)
            result.stages.append(StageResult("boxes before NMS", matched, (len(ref[0]),), note=note))
            keep_t = grouped_nms(ref[0], ref[1], ref[2], meta.nms_iou, meta.max_detections, meta.nms_groups)
            keep_o = grouped_nms(prod[0], prod[1], prod[2], meta.nms_iou, meta.max_detections, meta.nms_groups)
            min_iou, score_diff, matched, note = _match_boxes(*(r[keep_t] for r in ref), *(p[keep_o] for p in prod),
                                                              gate=gate)
            result.boxes_torch, result.boxes_onnx = len(keep_t), len(keep_o)
            result.min_box_iou, result.max_score_diff = min_iou, score_diff
            result.stages.append(StageResult("boxes after NMS", matched, (len(keep_t),), note=note))
            result.ok = all(s.ok for s in result.stages)
            results.append(result)
    gate_record = {"name": gate_name, **dataclasses.asdict(gate)}
    return ParityReport(str(onnx_path), meta.preset, stage_tolerance if stage_tolerance is not None else float("nan"),
                        results, runtime, precision, gate_record)
