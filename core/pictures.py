"""Bird's-eye pictures of a cloud with its detections and, when labelled, its ground truth.

The picture is read as a map: x (forward) up, y (left) to the left, the sensor at the range rings' centre. It
has a 10 m metric grid with range rings, a scale bar, a legend, the points shaded by height on a dark ground,
each detection outlined in its class colour with its heading and score, and each labelled box in white.
The colours are shared with the Rerun recordings (:mod:`tadp.runtime.recording`) and the viewer page."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .geometry import bev_corners

__all__ = ["draw_bev", "point_colours", "picture_ranges", "CLASS_COLOURS", "GROUND_TRUTH_COLOUR", "to_pixel"]

# RGB by class index (Car first); the last for classes past the table.
CLASS_COLOURS = ((40, 220, 90), (255, 150, 30), (60, 160, 255), (240, 70, 220), (230, 230, 60))
GROUND_TRUTH_COLOUR = (255, 255, 255)
_BACKGROUND = (18, 20, 26)
_GRID = (52, 56, 66)
_RING = (70, 76, 90)

# A perceptual ramp (dark blue -> cyan -> yellow) for heights from the road up.
_RAMP = np.array([(40, 60, 150), (40, 140, 200), (80, 210, 190), (200, 230, 90), (255, 200, 60)], dtype=np.float64)


def point_colours(points: np.ndarray, by: str = "height", low: float = -2.5, high: float = 1.5) -> np.ndarray:
    """``[N, 3]`` uint8 colours of ``points [N, >= 4]``: by height (``low``-``high`` metres over the ramp) or
    by reflectance (0-1, grey)."""
    points = np.asarray(points)
    if by == "intensity":
        grey = np.clip(points[:, 3], 0.0, 1.0) * 215 + 40
        return np.repeat(grey[:, None], 3, axis=1).astype(np.uint8)
    t = np.clip((points[:, 2] - low) / (high - low), 0.0, 1.0) * (len(_RAMP) - 1)
    k = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - k)[:, None]
    return (_RAMP[k] * (1 - f) + _RAMP[k + 1] * f).astype(np.uint8)


def picture_ranges(points: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """``(x_range, y_range)`` in metres: KITTI's camera field of view (0-70.4 ahead, +-40 aside) for a
    front-only cloud, and +-70.4 ahead and behind for a full sweep (more than 5% of its points behind)."""
    points = np.asarray(points)
    behind = np.count_nonzero(points[:, 0] < -2.0) > 0.05 * max(len(points), 1)
    return ((-70.4, 70.4) if behind else (0.0, 70.4)), (-40.0, 40.0)


def to_pixel(x: float, y: float, x_range, y_range, pixels_per_metre: float) -> tuple[float, float]:
    """The picture's ``(column, row)`` of LiDAR ``(x, y)``."""
    return (y_range[1] - y) * pixels_per_metre, (x_range[1] - x) * pixels_per_metre


def _corners(box: dict) -> list[tuple[float, float]]:
    values = np.array([box["x"], box["y"], box["z"], box["l"], box["w"], box["h"], box["yaw"]], dtype=np.float64)
    return [tuple(corner) for corner in bev_corners(values)]


def _as_dict(box) -> dict:
    if isinstance(box, dict):
        return box
    return {k: getattr(box, k) for k in ("x", "y", "z", "l", "w", "h", "yaw", "score", "label", "class_index")}


def draw_bev(points: np.ndarray, boxes, path: str | Path, ground_truth: tuple[np.ndarray, list[str]] | None = None,
             x_range=None, y_range=None, pixels_per_metre: float = 10.0, title: str | None = None) -> Path:
    """Write the PNG of ``points [N, >= 4]``, ``boxes`` (:class:`tadp.core.pipeline.Box` or the JSON box schema)
    and ``ground_truth`` (``[M, 7]`` LiDAR boxes x, y, z, l, w, h, yaw and their types). ``x_range`` and
    ``y_range`` default to :func:`picture_ranges`."""
    from PIL import Image, ImageDraw, ImageFont

    auto_x, auto_y = picture_ranges(points)
    x_range, y_range = x_range or auto_x, y_range or auto_y
    ppm = pixels_per_metre
    width, height = int((y_range[1] - y_range[0]) * ppm), int((x_range[1] - x_range[0]) * ppm)
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = _BACKGROUND
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    font = ImageFont.load_default(size=max(11, int(ppm * 1.3)))
    pixel = lambda x, y: to_pixel(x, y, x_range, y_range, ppm)  # noqa: E731

    for x in np.arange(math.ceil(x_range[0] / 10) * 10, x_range[1] + 1e-6, 10.0):  # the metric grid
        draw.line([pixel(x, y_range[0]), pixel(x, y_range[1])], fill=_GRID)
    for y in np.arange(math.ceil(y_range[0] / 10) * 10, y_range[1] + 1e-6, 10.0):
        draw.line([pixel(x_range[0], y), pixel(x_range[1], y)], fill=_GRID)
    cx, cy = pixel(0.0, 0.0)
    for radius in range(10, int(math.hypot(max(map(abs, x_range)), max(map(abs, y_range)))) + 1, 10):
        r = radius * ppm
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], outline=_RING)
        lx, ly = pixel(radius * math.cos(math.radians(30)), radius * math.sin(math.radians(30)))
        if 4 <= lx < width - 40 and 0 <= ly < height - font.size:
            draw.text((lx + 2, ly), f"{radius} m", fill=_RING, font=font)

    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    col, row = pixel(pts[:, 0], pts[:, 1])
    col, row = col.astype(int), row.astype(int)
    inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
    order = np.argsort(pts[inside, 2])  # higher points drawn last, so walls and cars stand out from the road
    canvas = np.asarray(picture).copy()
    rows, cols, colours = row[inside][order], col[inside][order], point_colours(pts[inside][order])
    dot = max(1, int(round(ppm / 6)))  # 2 px at 10 px/m: a 64-beam ring stays a line, not dust
    for dr in range(dot):
        for dc in range(dot):
            canvas[np.minimum(rows + dr, height - 1), np.minimum(cols + dc, width - 1)] = colours
    picture = Image.fromarray(canvas)
    draw = ImageDraw.Draw(picture)

    if ground_truth is not None:
        for values, kind in zip(np.asarray(ground_truth[0]).reshape(-1, 7), ground_truth[1]):
            box = dict(zip(("x", "y", "z", "l", "w", "h", "yaw"), map(float, values)))
            draw.polygon([pixel(*p) for p in _corners(box)], outline=GROUND_TRUTH_COLOUR, width=2)
    for box in map(_as_dict, boxes):
        colour = CLASS_COLOURS[min(int(box.get("class_index", 0)), len(CLASS_COLOURS) - 1)]
        corners = _corners(box)
        draw.polygon([pixel(*p) for p in corners], outline=colour, width=2)
        front = ((corners[0][0] + corners[3][0]) / 2, (corners[0][1] + corners[3][1]) / 2)
        draw.line([pixel(box["x"], box["y"]), pixel(*front)], fill=colour, width=2)
        top = min(corners, key=lambda p: pixel(*p)[1])
        tx, ty = pixel(*top)
        draw.text((tx + 3, ty - font.size - 2), f"{box['score']:.2f}", fill=colour, font=font)

    # Scale bar (10 m) and legend, bottom left and top left.
    bar_x, bar_y = 16, height - 20
    draw.rectangle([bar_x, bar_y, bar_x + 10 * ppm, bar_y + 4], fill=(230, 230, 230))
    draw.text((bar_x, bar_y - font.size - 4), "10 m", fill=(230, 230, 230), font=font)
    entries = [(CLASS_COLOURS[0], "detection (score)")]
    if ground_truth is not None:
        entries.append((GROUND_TRUTH_COLOUR, "ground truth"))
    entries.append((tuple(int(v) for v in _RAMP[-1]), "points: high"))
    entries.append((tuple(int(v) for v in _RAMP[0]), "points: road"))
    legend_y = 10
    if title:
        draw.text((16, legend_y), title, fill=(230, 230, 230), font=font)
        legend_y += font.size + 8
    for colour, text in entries:
        draw.rectangle([16, legend_y + 2, 16 + font.size, legend_y + 2 + font.size], outline=colour, width=2)
        draw.text((22 + font.size, legend_y), text, fill=(220, 220, 220), font=font)
        legend_y += font.size + 8
    path = Path(path)
    picture.save(path)
    return path
