"""A robust XY extent of a cloud: the bounds of its largest dense region, so that sparse stray points
(flying pixels, reflections metres away) never decide a grid. (N, 3) points in, (x_min, x_max, y_min, y_max) out."""

from __future__ import annotations

import cv2
import numpy as np

from binseg._checks import InputError
from binseg.localization.plane import compiled_kernels
from binseg.types import finite_rows

#: Most cells per side of the occupancy histogram; fewer for small clouds, so that a cell of the scene
#: holds about POINTS_PER_CELL points.
MAX_HISTOGRAM_CELLS = 128
POINTS_PER_CELL = 12
_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


def _histogram(xy: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(num_cells, num_cells) float64 counts of the (N, 2) float64 points inside [low, high] (axis 0 = x,
    as np.histogram2d's), num_cells for about POINTS_PER_CELL points a cell of the scene."""
    kernels = compiled_kernels()
    if kernels is not None:  # one pass to count the points inside, one to bin them; no copies
        num_inside = kernels.count_inside(xy, low[0], low[1], high[0], high[1])
    else:
        inside = (xy[:, 0] >= low[0]) & (xy[:, 0] <= high[0]) & (xy[:, 1] >= low[1]) & (xy[:, 1] <= high[1])
        xy = xy[inside]
        num_inside = len(xy)
    num_cells = int(np.clip(np.sqrt(num_inside / POINTS_PER_CELL), 8, MAX_HISTOGRAM_CELLS))
    size = np.maximum((high - low) / num_cells, 1e-6)
    if kernels is not None:
        counts = np.zeros(num_cells * num_cells, np.int64)
        kernels.histogram_inside(xy, low[0], low[1], high[0], high[1], size[0], size[1], num_cells, counts)
    else:
        # bincount on cell indices: 5x faster than np.histogram2d.
        index = np.clip(((xy - low) / size).astype(np.int64), 0, num_cells - 1)
        counts = np.bincount(index[:, 0] * num_cells + index[:, 1], minlength=num_cells * num_cells)
    return counts.reshape(num_cells, num_cells).astype(np.float64)


def _dense_bounds(xy: np.ndarray, low: np.ndarray, high: np.ndarray, min_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of the densest region of the (N, 2) points inside [low, high]."""
    counts = _histogram(xy, low, high)
    num_cells = len(counts)
    size = np.maximum((high - low) / num_cells, 1e-6)
    occupied = counts[counts > 0]
    # A stray point sits alone in its cell; the scene fills its cells with many points each.
    dense = counts >= max(2.0, min_fraction * float(np.median(occupied)))
    # Close one-cell gaps (shadows, holes) so that one surface stays one region.
    closed = cv2.morphologyEx(dense.astype(np.uint8), cv2.MORPH_CLOSE, _CROSS,
                              borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    num, labels = cv2.connectedComponents((closed | dense).astype(np.uint8), connectivity=8)
    if num <= 1:
        return low, high
    # The region holding the most points wins (not the most cells: strays can fill sparse cells).
    weight = np.bincount(labels.ravel(), weights=counts.ravel(), minlength=num)
    weight[0] = 0
    cols, rows = np.nonzero(labels == int(np.argmax(weight)))  # histogram2d: axis 0 = x
    return low + size * np.array([cols.min(), rows.min()]), low + size * np.array([cols.max() + 1, rows.max() + 1])


def robust_extent(points: np.ndarray, *, min_fraction: float = 0.05, max_points: int = 50_000) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max), metres, of the largest dense region of a cloud.

    points : (N, 3) or (..., 3) float ndarray, metres, z up; NaN rows are ignored.
    min_fraction : a histogram cell is dense when it holds at least this fraction of the median occupied
        cell's count (and at least 2 points).
    Two passes: a coarse histogram on percentile bounds finds the region, a second one on that region
    sharpens its edges (to 1/128 of its size for clouds of 200k points).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> plate = np.column_stack([rng.uniform(0, 1, (20000, 2)), np.zeros(20000)])
    >>> stray = np.array([[15.0, -12.0, 3.0], [-4.0, 0.5, 0.0]])
    >>> np.allclose(robust_extent(np.concatenate([plate, stray])), [0, 1, 0, 1], atol=0.03)
    True
    """
    points = np.asarray(points)
    if points.shape[-1] != 3 or not np.issubdtype(points.dtype, np.number):
        raise InputError(f"points must be a numeric (N, 3) array, got shape {points.shape} and dtype {points.dtype}")
    points = points.reshape(-1, 3)
    step = max(1, len(points) // max_points)
    kernels = compiled_kernels()
    if kernels is not None and points.dtype in (np.float32, np.float64):
        rows = np.empty((-(-len(points) // step), 3), np.float64)
        xy = rows[:kernels.subsample(np.ascontiguousarray(points).reshape(-1), step, rows), :2]
    else:
        xy = points[::step][finite_rows(points[::step])][:, :2].astype(np.float64)
    if len(xy) < 3:
        raise InputError(f"points must hold at least 3 finite points to find an extent, got {len(xy)}")
    # Order statistics by partition (a full sort per percentile costs more than the rest together).
    k_low, k_high = int(0.01 * (len(xy) - 1)), int(0.99 * (len(xy) - 1))
    ordered = [np.partition(xy[:, a], (k_low, k_high)) for a in (0, 1)]
    low = np.array([ordered[0][k_low], ordered[1][k_low]])
    high = np.array([ordered[0][k_high], ordered[1][k_high]])
    span = np.maximum(high - low, 1e-3)
    low, high = low - 0.5 * span, high + 0.5 * span
    low, high = _dense_bounds(xy, low, high, min_fraction)
    pad = 0.02 * (high - low) + 1e-6
    low, high = low - pad, high + pad
    low, high = _dense_bounds(xy, low, high, min_fraction)
    return float(low[0]), float(high[0]), float(low[1]), float(high[1])
