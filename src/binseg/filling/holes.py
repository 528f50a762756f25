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


def remove_spikes(depth: np.ndarray, *, height: float, radius: int = 3) -> np.ndarray:
    """The depth map with spike cells made holes, so that filling replaces them: a cell more than `height`
    metres above every other valid cell within `radius` cells (a (2 radius + 1)^2 window), or below every
    one, or with no other valid cell in that window at all. A flying pixel or a reflection is such a cell:
    the highest point wins its cell, so one stray point above a bin sets it, and filling would spread it
    over the holes around. Anything two or more cells wide is kept.

    depth : (rows, cols) float32, NaN = hole. Returns a new array; the input is not modified.

    >>> d = np.full((7, 7), 0.1, np.float32); d[3, 3] = 2.0
    >>> int(np.isnan(remove_spikes(d, height=0.05)).sum()), float(remove_spikes(d, height=5.0)[3, 3])
    (1, 2.0)
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth)
    ring = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    ring[radius, radius] = 0
    # OpenCV's dilate / erode are the max / min filters over the ring (10x faster than scipy.ndimage's with a
    # footprint), with the outside of the map as -inf / +inf: it neither raises nor lowers a neighbourhood.
    highest = cv2.dilate(np.where(valid, depth, -np.inf).astype(np.float32), ring,
                         borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    lowest = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), ring,
                       borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    with np.errstate(invalid="ignore"):
        spike = valid & ((depth > highest + height) | (depth < lowest - height) | ~np.isfinite(highest))
    if not spike.any() or np.array_equal(spike, valid):  # lone cells only: nothing to tell a spike from
        return depth.copy()
    return np.where(spike, np.float32(np.nan), depth)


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
    filled = np.where(hole, np.float32(0), depth).astype(np.float32, copy=False)
    valid = (~hole).astype(np.float32)
    if labels is not None:
        labels = np.asarray(labels, dtype=np.uint8).copy()
        votes_workpiece = (~hole & (labels == WORKPIECE)).astype(np.float32)
        votes_any = (~hole & (labels != IGNORE)).astype(np.float32)
    radius = kernel // 2
    for _ in range(max_iterations):
        hole_rows = np.flatnonzero(hole.any(axis=1))
        if len(hole_rows) == 0:
            break
        hole_cols = np.flatnonzero(hole.any(axis=0))
        # Only the bounding box of the remaining holes (plus the kernel radius) can change.
        window = (slice(max(hole_rows[0] - radius, 0), hole_rows[-1] + radius + 1),
                  slice(max(hole_cols[0] - radius, 0), hole_cols[-1] + radius + 1))
        count = _box_sum(valid[window], kernel)
        is_new = hole[window] & (count > 0)
        np.divide(_box_sum(filled[window], kernel), count, out=filled[window], where=is_new)
        if labels is not None:
            workpiece_votes = _box_sum(votes_workpiece[window], kernel)
            any_votes = _box_sum(votes_any[window], kernel)
            voted = np.where(any_votes == 0, IGNORE,
                             np.where(2 * workpiece_votes > any_votes, WORKPIECE, BACKGROUND)).astype(np.uint8)
            np.copyto(labels[window], voted, where=is_new)
            votes_workpiece[window] += is_new & (voted == WORKPIECE)
            votes_any[window] += is_new & (voted != IGNORE)
        valid[window] += is_new
        hole[window] &= ~is_new
    return filled, labels
