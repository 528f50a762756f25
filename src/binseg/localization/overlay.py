"""Pictures of a bin detection: its outlines drawn onto an RGB picture of a Grid (a segment overlay, a
height map), and a stand-alone picture of a cloud with its detection (for `binseg cell --overlay`)."""

from __future__ import annotations

import cv2
import numpy as np

from binseg.types import Grid

INTERIOR_RGB = (40, 220, 60)
FLOOR_RGB = (250, 200, 30)
ROI_RGB = (255, 255, 255)
#: Sub-pixel bits for cv2.polylines: vertices land within 1/16 of a picture pixel.
_SHIFT = 4


def _to_picture(xy: np.ndarray, grid: Grid, scale: float, rows: int, flip_y: bool) -> np.ndarray:
    col = (np.asarray(xy, dtype=np.float64)[:, 0] - grid.origin_xy[0]) / grid.pixel_size
    row = (np.asarray(xy, dtype=np.float64)[:, 1] - grid.origin_xy[1]) / grid.pixel_size
    # Cell (row, col) covers picture pixels [col * scale, (col + 1) * scale): its centre is at + 0.5.
    u, v = (col + 0.5) * scale - 0.5, (row + 0.5) * scale - 0.5
    if flip_y:
        v = rows - 1 - v
    return np.round(np.column_stack([u, v]) * (1 << _SHIFT)).astype(np.int32)


def draw_detection(image: np.ndarray, grid: Grid, detection, *, flip_y: bool = True, thickness: int | None = None,
                   draw_roi: bool = True) -> np.ndarray:
    """A copy of an RGB picture of a grid with the detection's interior (green), floor (yellow) and roi
    (white) outlines drawn on it.

    image : (rows * s, cols * s, 3) uint8 — a picture of `grid` enlarged by a whole factor s >= 1
        (pictures.for_display), +y up when flip_y (as pictures.depth_to_rgb and overlay_labels draw it).
    detection : a BinDetection or Cell (inner_polygon_xy, floor_polygon_xy, roi).
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be a (rows, cols, 3) uint8 RGB array, got {image.shape} {image.dtype}")
    scale = image.shape[0] / grid.shape[0]
    if scale < 1 or scale != int(scale) or image.shape[1] != grid.shape[1] * scale:
        raise ValueError(f"image shape {image.shape[:2]} must be a whole multiple of grid shape {grid.shape}")
    out = image.copy()
    width = thickness or max(1, int(scale) // 2)
    rows = image.shape[0]
    if draw_roi:
        x_min, x_max, y_min, y_max = detection.roi
        box = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]])
        cv2.polylines(out, [_to_picture(box, grid, scale, rows, flip_y)], True, ROI_RGB, 1, cv2.LINE_AA, _SHIFT)
    for polygon, colour in ((detection.floor_polygon_xy, FLOOR_RGB), (detection.inner_polygon_xy, INTERIOR_RGB)):
        cv2.polylines(out, [_to_picture(polygon, grid, scale, rows, flip_y)], True, colour, width, cv2.LINE_AA, _SHIFT)
    return out


def detection_picture(points: np.ndarray, detection, *, pixel_size: float = 0.003, min_side: int = 600) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB: the highest point per cell of a cloud (turbo colours, +y up) over the
    detection's roi plus 10 cm, with the detection drawn on it."""
    from binseg.pictures import depth_to_rgb, for_display
    from binseg.types import finite_rows

    x_min, x_max, y_min, y_max = detection.roi
    pad = 0.1
    x_min, x_max, y_min, y_max = x_min - pad, x_max + pad, y_min - pad, y_max + pad
    pixel = max(pixel_size, max(x_max - x_min, y_max - y_min) / 2000)
    shape = (int(np.ceil((y_max - y_min) / pixel)), int(np.ceil((x_max - x_min) / pixel)))
    grid = Grid(origin_xy=(x_min + pixel / 2, y_min + pixel / 2), pixel_size=pixel, shape=shape)
    flat = np.asarray(points).reshape(-1, 3)
    flat = flat[finite_rows(flat)].astype(np.float64)
    cell = grid.cells_of(flat)
    height = np.full(grid.num_cells, -np.inf)
    np.maximum.at(height, cell[cell >= 0], flat[cell >= 0, 2])
    height = np.where(np.isfinite(height), height, np.nan).reshape(shape)
    low = detection.floor_z - 0.01
    high = max(detection.rim_z, low + 0.02) + 0.02
    picture = for_display(depth_to_rgb(height, low=low, high=high), min_side=min_side)
    return draw_detection(picture, grid, detection)
