"""The detector's stages, named once. The export adapters, ``tadp info``, the profiler attribution of
``tadp bench`` and the parity report all read this table.

``modules``: the model attributes that hold the stage's parameters (empty: no parameters of its own; an attribute a
model does not have, or holds None, counts nothing).
``sources``: file names (or path fragments) whose code belongs to the stage; the profiler attributes an
ONNX node to the stage of the innermost project frame of its stack trace. ``methods``: the detector's methods
(``models/detector.py``) that run the stage, for code the exporter records no deeper frame of (the BEV map's
scatter, say). ``outputs``: the stage-debug graph's tensors that the stage produces (the parity report
compares them).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Stage", "STAGES", "STAGE_NAMES", "STAGE_OUTPUTS", "stage_of_output", "stage_of_stack"]


@dataclass(frozen=True)
class Stage:
    name: str
    modules: tuple[str, ...]
    sources: tuple[str, ...]
    outputs: tuple[str, ...]
    methods: tuple[str, ...] = ()


STAGES: tuple[Stage, ...] = (
    Stage("voxelize", ("voxelizer",), ("voxelizer.py",), ("voxel_features", "voxel_coords"), ("voxelize",)),
    Stage("index maps", (), ("index_maps.py",), ()),
    # PointPillars' pillar net and scatter take the sparse backbone's place.
    Stage("sparse backbone", ("vfe", "backbone_3d"), ("/sparse/", "sparse_backbone.py", "pillars.py"), ("bev_map",),
          ("bev_map",)),
    Stage("neck", ("backbone_2d",), ("tfra.py", "msfa.py", "tadp_neck.py", "base_bev_backbone.py", "layers.py"),
          ("neck_features",), ("neck",)),
    Stage("head", ("dense_head",), ("heads.py", "deform_conv.py"),
          ("cls_probs", "box_maps", "dir_maps", "iou_maps"), ("head",)),
    Stage("decode", (), ("box_coder.py",), ("anchor_boxes", "anchor_scores", "anchor_labels"),
          ("decode", "decode_all", "_scores", "_boxes", "_per_anchor", "of_anchor")),
)
STAGE_NAMES = tuple(s.name for s in STAGES)
# Extra outputs of the stage-by-stage debug export, in order, after the production outputs.
STAGE_OUTPUTS = tuple(o for s in STAGES for o in s.outputs)


def stage_of_output(output: str) -> str:
    return next(s.name for s in STAGES if output in s.outputs)


def stage_of_stack(stack: str, default: str | None = "decode") -> str | None:
    """The stage of an exported node, from the innermost project frame of its stack trace (file and code line).
    The exporter records frames down to module ``forward`` calls, so map construction shows as the
    ``self.index_map(x)`` line of a sparse conv; in the detector's own file the method names the stage; nodes
    with no project frame at all (shape arithmetic the exporter shares between stages) get ``default``: counted
    as decoding, unless the caller places them itself."""
    lines = stack.splitlines()
    frames = [(lines[i].strip(), lines[i + 1].strip() if i + 1 < len(lines) else "")
              for i in range(len(lines)) if lines[i].strip().startswith("File ")]
    for where, code in reversed(frames):
        if "index_map(" in code:
            return "index maps"
        for stage in STAGES:
            if any(source in where for source in stage.sources):
                return stage.name
        if "detector.py" in where:
            method = where.rsplit(" in ", 1)[-1].strip()
            for stage in STAGES:
                if method in stage.methods:
                    return stage.name
    return default
