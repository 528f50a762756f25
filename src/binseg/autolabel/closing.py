"""Section III-C of the paper: point labels -> labelled depth map -> morphological closing -> point labels.

The depth map comes from the core stages (fit_grid, cloud_to_depth, labels_to_cells, fill_holes), so the
labels line up cell for cell with what training later projects from the same cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from binseg._checks import InputError
from binseg.filling import fill_holes
from binseg.projection import cells_to_labels, cloud_to_depth, fit_grid, labels_to_cells
from binseg.types import BACKGROUND, IGNORE, WORKPIECE, DepthMap


@dataclass(frozen=True, eq=False)
class LabelledMap:
    """A labelled depth map before and after closing, with the closed labels back on the points.

    depth_map : raw projection (NaN holes) with the point <-> cell correspondence.
    filled : (rows, cols) float32 — hole-free heights, metres.
    raw_cells : (rows, cols) uint8 — label of each cell's highest point, holes filled by label vote.
    cells : (rows, cols) uint8 — raw_cells after closing (then opening) of the workpiece region.
    point_labels : (N,) uint8 — every point takes its cell's closed label; points never projected
        (NaN rows) keep their input label.
    """

    depth_map: DepthMap
    filled: np.ndarray
    raw_cells: np.ndarray
    cells: np.ndarray
    point_labels: np.ndarray


def _check_kernel(kernel, name: str) -> int:
    if isinstance(kernel, bool) or int(kernel) != kernel or kernel < 1 or kernel % 2 == 0:
        raise InputError(f"{name} kernel must be an odd integer >= 1, got {kernel!r}")
    return int(kernel)


def _morphology(cell_labels: np.ndarray, kernel: int, operation: int) -> np.ndarray:
    cell_labels = np.asarray(cell_labels)
    if cell_labels.ndim != 2:
        raise InputError(f"cell labels must be a (rows, cols) array, got shape {cell_labels.shape}")
    out = cell_labels.astype(np.uint8, copy=True)
    if kernel == 1:
        return out
    is_workpiece = (cell_labels == WORKPIECE).astype(np.uint8)
    # Beyond the map edge the labels are unknown. For the closing, padding with a copy of the edge neither
    # erodes a part that touches it nor closes a background strip along it (OpenCV's default border counts
    # the outside as workpiece during the erosion; BORDER_REPLICATE replicates the already dilated edge).
    # For the opening, a copy would grow a speck on the edge into a blob that survives: pad with background.
    pad = 2 * (kernel // 2)
    padded = np.pad(is_workpiece, pad, mode="edge" if operation == cv2.MORPH_CLOSE else "constant")
    result = cv2.morphologyEx(padded, operation, np.ones((kernel, kernel), np.uint8))
    result = result[pad:pad + cell_labels.shape[0], pad:pad + cell_labels.shape[1]] > 0
    known = cell_labels != IGNORE
    out[result & known] = WORKPIECE
    out[~result & known] = BACKGROUND
    return out


def close_labels(cell_labels: np.ndarray, *, kernel: int) -> np.ndarray:
    """Morphological closing (dilation, then erosion) of the WORKPIECE cells with a kernel x kernel square.

    cell_labels : (rows, cols) uint8 BACKGROUND / WORKPIECE / IGNORE. kernel : odd >= 1 (1 = no change).
    Closing only adds workpiece: background gaps narrower than the kernel inside or between workpiece
    regions (points the difference rule missed) become workpiece; IGNORE cells stay IGNORE.
    Returns a new (rows, cols) uint8 array.

    >>> labels = np.zeros((5, 7), np.uint8); labels[:, :3] = 1; labels[2, 1] = 0
    >>> close_labels(labels, kernel=3)[2].tolist()
    [1, 1, 1, 0, 0, 0, 0]
    """
    return _morphology(cell_labels, _check_kernel(kernel, "closing"), cv2.MORPH_CLOSE)


def open_labels(cell_labels: np.ndarray, *, kernel: int) -> np.ndarray:
    """Morphological opening (erosion, then dilation) of the WORKPIECE cells: removes workpiece specks and
    lines narrower than the kernel (background points the difference rule called workpiece: sensor noise,
    flying pixels at the bin rim). Not in the paper; see docs/LABELLING.md for what it buys.

    >>> labels = np.zeros((5, 7), np.uint8); labels[1:4, 3:6] = 1; labels[0, 0] = 1
    >>> opened = open_labels(labels, kernel=3); int(opened[0, 0]), int(opened[1:4, 3:6].sum())
    (0, 9)
    """
    return _morphology(cell_labels, _check_kernel(kernel, "opening"), cv2.MORPH_OPEN)


def label_depth_map(points: np.ndarray, point_labels: np.ndarray, *, pixel_size: float, pixel_size_rule: str,
                    frame_size: int, fill_kernel: int, closing_kernel: int, opening_kernel: int = 1,
                    roi: tuple[float, float, float, float] | None = None) -> LabelledMap:
    """Project labelled points, fill holes, close (then open) the labels and map them back to the points.

    points : (N, 3) float32 ndarray — metres, z up; NaN rows allowed.
    point_labels : (N,) uint8 — e.g. from label_by_difference.
    pixel_size, pixel_size_rule, frame_size, roi : the grid, as in preprocessing (fit_grid).
    fill_kernel : k of blur-k; closing_kernel, opening_kernel : sides of the squares (odd, 1 = none).
    """
    points = np.asarray(points)
    point_labels = np.asarray(point_labels)
    if point_labels.shape != (len(points),):
        raise InputError(f"point labels must have shape ({len(points)},), got {point_labels.shape}")
    grid = fit_grid(points, pixel_size=pixel_size, frame_size=frame_size, rule=pixel_size_rule, roi=roi)
    depth_map = cloud_to_depth(points, grid)
    raw_cells = labels_to_cells(point_labels, depth_map)
    filled, raw_cells = fill_holes(depth_map.depth, kernel=fill_kernel, labels=raw_cells)
    cells = open_labels(close_labels(raw_cells, kernel=closing_kernel), kernel=opening_kernel)
    closed_points = cells_to_labels(cells.ravel(), depth_map.point_cell, outside_label=IGNORE)
    not_projected = depth_map.point_cell < 0
    closed_points[not_projected] = point_labels[not_projected]
    return LabelledMap(depth_map=depth_map, filled=filled, raw_cells=raw_cells, cells=cells,
                       point_labels=closed_points)
