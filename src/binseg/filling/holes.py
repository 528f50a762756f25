"""Hole filling, the paper's blur-k (equation 3): each empty cell takes the mean of the valid cells in its
k x k neighbourhood (valid = measured or already filled), iterated until no hole is left."""

from __future__ import annotations

import cv2
import numpy as np

from binseg._checks import InputError, check_kernel
from binseg.types import BACKGROUND, IGNORE, WORKPIECE


def _box_sum(array: np.ndarray, kernel: int) -> np.ndarray:
    return cv2.boxFilter(array, ddepth=-1, ksize=(kernel, kernel), normalize=False,
                         borderType=cv2.BORDER_CONSTANT)


def fill_holes(depth: np.ndarray, *, kernel: int = 5, labels: np.ndarray | None = None,
               max_iterations: int = 100_000) -> tuple[np.ndarray, np.ndarray | None]:
    """Fill every NaN cell of a depth map with blur-k; optionally vote labels of the filled cells.

    depth : (rows, cols) float32 ndarray — metres; NaN = hole.
    kernel : k, odd, >= 3.
    labels : (rows, cols) uint8 ndarray (BACKGROUND / WORKPIECE / IGNORE) or None. A filled cell takes the
        majority label of its valid neighbours (ties go to BACKGROUND; IGNORE neighbours do not vote).
    Returns (filled depth without NaN, filled labels or None). Inputs are not modified. Each iteration is
    one normalized box filter over the bounding box of the remaining holes.

    >>> d = np.array([[1, 1, 1], [1, np.nan, 3], [3, 3, 3]], np.float32)
    >>> float(fill_holes(d, kernel=3)[0][1, 1])
    2.0
    """
    kernel = check_kernel(kernel)
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"depth must be a (rows, cols) array, got shape {depth.shape}")
    if labels is not None and np.shape(labels) != depth.shape:
        raise InputError(f"labels shape {np.shape(labels)} does not match depth shape {depth.shape}")
    hole = ~np.isfinite(depth)
    if hole.all():
        raise InputError("depth map has no valid cell to fill from; the cloud projected to nothing")
    filled = np.where(hole, 0, depth).astype(np.float32)
    valid = (~hole).astype(np.float32)
    if labels is not None:
        labels = np.asarray(labels, dtype=np.uint8).copy()
        is_workpiece = (valid > 0) & (labels == WORKPIECE)
        votes_workpiece = is_workpiece.astype(np.float32)
        votes_any = ((valid > 0) & (labels != IGNORE)).astype(np.float32)
    radius = kernel // 2
    for _ in range(max_iterations):
        rows, cols = np.nonzero(hole)
        if len(rows) == 0:
            break
        window = (slice(max(rows.min() - radius, 0), rows.max() + radius + 1),
                  slice(max(cols.min() - radius, 0), cols.max() + radius + 1))
        count = _box_sum(valid[window], kernel)
        total = _box_sum(filled[window], kernel)
        is_new = hole[window] & (count > 0)
        window_filled = filled[window]
        window_filled[is_new] = total[is_new] / count[is_new]
        if labels is not None:
            workpiece_votes = _box_sum(votes_workpiece[window], kernel)[is_new]
            any_votes = _box_sum(votes_any[window], kernel)[is_new]
            new_labels = np.where(2 * workpiece_votes > any_votes, WORKPIECE, BACKGROUND).astype(np.uint8)
            new_labels[any_votes == 0] = IGNORE
            labels[window][is_new] = new_labels
            votes_workpiece[window][is_new] = new_labels == WORKPIECE
            votes_any[window][is_new] = new_labels != IGNORE
        valid[window][is_new] = 1
        hole[window][is_new] = False
    return filled, labels
