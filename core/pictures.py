"""A bird's-eye picture of a cloud with its detections: points by height, boxes with heading and score."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["draw_bev"]


def draw_bev(points: np.ndarray, boxes, path: str | Path, x_range=(0.0, 70.4), y_range=(-40.0, 40.0),
             pixels_per_metre: float = 10.0) -> Path:
    """Write a PNG: x (forward) up, y (left) to the left; points shaded by height, each box drawn with a line
    from its centre along its heading and its score."""
    from PIL import Image, ImageDraw

    width = int((y_range[1] - y_range[0]) * pixels_per_metre)
    height = int((x_range[1] - x_range[0]) * pixels_per_metre)
    image = np.zeros((height, width, 3), dtype=np.uint8)
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    row = ((x_range[1] - pts[:, 0]) * pixels_per_metre).astype(int)
    col = ((y_range[1] - pts[:, 1]) * pixels_per_metre).astype(int)
    inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
    shade = np.clip((pts[inside, 2] + 2.5) / 4.0, 0, 1)
    image[row[inside], col[inside]] = (np.stack([0.3 + 0.7 * shade, 0.3 + 0.7 * shade, np.ones_like(shade)], 1)
                                       * 200).astype(np.uint8)
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)

    def to_pixel(x, y):
        return ((y_range[1] - y) * pixels_per_metre, (x_range[1] - x) * pixels_per_metre)

    for box in boxes:
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        corners = [(box.x + dx * c - dy * s, box.y + dx * s + dy * c)
                   for dx, dy in ((box.l / 2, box.w / 2), (-box.l / 2, box.w / 2), (-box.l / 2, -box.w / 2),
                                  (box.l / 2, -box.w / 2))]
        draw.polygon([to_pixel(*p) for p in corners], outline=(255, 80, 60))
        draw.line([to_pixel(box.x, box.y), to_pixel(box.x + box.l / 2 * c, box.y + box.l / 2 * s)],
                  fill=(255, 220, 0), width=2)
        draw.text(to_pixel(*corners[0]), f"{box.score:.2f}", fill=(255, 255, 255))
    path = Path(path)
    picture.save(path)
    return path
