"""Grid construction: the resolution factor r (pixel size) and the XY extent of the depth map.

The extent is the roi when one is given, else the robust extent of the points (robust_extent): stray points
(flying pixels, reflections) never decide the grid, and points outside it are not projected (they get
background). The grid is bounded (MAX_GRID_CELLS), and a cloud far larger than any bin is refused with a
hint at its units."""

from __future__ import annotations

import math

import numpy as np

from binseg._checks import FrameFitError, GridSizeError, InputError, UnitsError, check_frame_size
from binseg.projection import _kernels
from binseg.types import Grid, finite_rows

#: Candidate pixel sizes for the "auto" rule, metres (0.5 mm ... 10 mm).
PIXEL_SIZE_CHOICES = (0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.004, 0.005, 0.006, 0.008, 0.010)
PIXEL_SIZE_RULES = ("paper", "auto", "fixed")
#: Most cells a grid may have (16.7 M, 4096 x 4096; about 0.3 GB of depth map and bookkeeping).
MAX_GRID_CELLS = 4096 * 4096
#: A robot cell's view is a few metres; a cloud wider than this is in other units (or not one scene).
MAX_SCENE_EXTENT_M = 50.0
#: robust_extent's coarse occupancy grid: this many cells across the central span of the points.
_COARSE_CELLS = 64
#: A group of touching coarse cells with fewer than this fraction of the points is stray, not scene.
_MIN_COMPONENT_FRACTION = 0.01


def _cells_needed(extent: float, pixel_size: float) -> int:
    # Same rounding as Grid.cells_of: the farthest point lands in cell round(extent / r).
    return int(math.floor(extent / pixel_size + 0.5)) + 1


def choose_pixel_size(extent_xy: tuple[float, float], *, pixel_size: float = 0.001, frame_size: int = 800,
                      rule: str = "paper", max_pixel_size: float | None = None,
                      max_frame_size: int | None = None) -> float:
    """Pick the resolution factor r for a cloud spanning extent_xy (metres) and a frame of frame_size pixels.

    rule "paper": r, or 2r if both sides of the map exceed the frame at r (then the map may still be cropped).
    rule "auto": the smallest r from PIXEL_SIZE_CHOICES (and >= pixel_size) at which the whole map fits.
        With frame growth (max_pixel_size and max_frame_size, PreprocessConfig): where that r exceeds
        max_pixel_size, the coarsest listed r within max_pixel_size if the map fits max_frame_size at it (the
        frame then grows, framing.fit_frame), else the smallest listed r at which it fits max_frame_size.
    rule "fixed": r as given; the map is cropped where it exceeds the frame.

    >>> choose_pixel_size((1.0, 0.9), pixel_size=0.001, frame_size=800)
    0.002
    >>> choose_pixel_size((1.0, 0.5), pixel_size=0.001, frame_size=800)
    0.001
    >>> choose_pixel_size((1.0, 0.5), pixel_size=0.001, frame_size=800, rule="auto")
    0.0015
    >>> choose_pixel_size((1.2, 1.0), pixel_size=0.002, frame_size=288, rule="auto")
    0.005
    >>> choose_pixel_size((1.2, 1.0), pixel_size=0.002, frame_size=288, rule="auto", max_pixel_size=0.004,
    ...                   max_frame_size=416)
    0.004
    """
    if rule not in PIXEL_SIZE_RULES:
        raise InputError(f"pixel size rule must be one of {', '.join(PIXEL_SIZE_RULES)}, got {rule!r}")
    if not (np.isfinite(pixel_size) and pixel_size > 0):
        raise InputError(f"pixel size must be a positive number of metres, got {pixel_size}")
    frame_size = check_frame_size(frame_size)
    width, height = (float(v) for v in extent_xy)
    if rule == "fixed":
        return float(pixel_size)
    if rule == "paper":
        exceeds = [_cells_needed(side, pixel_size) > frame_size for side in (width, height)]
        return float(2 * pixel_size if all(exceeds) else pixel_size)
    candidates = sorted({c for c in PIXEL_SIZE_CHOICES if c >= pixel_size - 1e-12} | {float(pixel_size)})
    fitting = _smallest_fitting(candidates, width, height, frame_size)
    if max_frame_size is not None and max_pixel_size is not None and (fitting is None or fitting > max_pixel_size):
        within = [c for c in candidates if c <= max_pixel_size + 1e-12]
        if within and _fits(within[-1], width, height, max_frame_size):
            return float(within[-1])
        frame_size = check_frame_size(max_frame_size)
        fitting = _smallest_fitting(candidates, width, height, frame_size)
    if fitting is not None:
        return float(fitting)
    largest = max(PIXEL_SIZE_CHOICES)
    raise FrameFitError(
        f"the cloud spans {width:.3f} x {height:.3f} m, which does not fit a {frame_size}-pixel frame even at "
        f"{largest * 1000:g} mm per pixel; crop the cloud to the bin (--roi), or use a larger --frame-size"
    )


def _fits(pixel_size: float, width: float, height: float, frame_size: int) -> bool:
    return max(_cells_needed(width, pixel_size), _cells_needed(height, pixel_size)) <= frame_size


def _smallest_fitting(candidates: list[float], width: float, height: float, frame_size: int) -> float | None:
    return next((c for c in candidates if _fits(c, width, height, frame_size)), None)


def robust_extent(xy: np.ndarray) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the dense region of the points, metres: stray points ignored.

    xy : (N, 2) or (N, 3) float ndarray, metres, all rows finite (a third column is ignored).

    The central span (1st-99th percentile) of the points sets a window three spans wide and a coarse
    occupancy grid on it (span / 64 per cell, or four point spacings if the points are sparser). Touching occupied cells form groups; the groups holding at
    least 1 % of the points are the scene, and the extent is the exact bounding box of their points. So a
    scene's own edge points always count (they touch the scene), and the result is the plain bounding box
    for a cloud without strays; a flying pixel metres (or centimetres) away is its own tiny group.

    >>> points = np.array([[0.0, 0.0], [0.1, 0.05]] * 50 + [[0.05, 0.02]] * 100 + [[3.0, -2.0]])
    >>> robust_extent(points)
    (0.0, 0.1, 0.0, 0.05)
    """
    xy = np.asarray(xy)
    kernels = _kernels_for(xy)
    if kernels is None:
        return _robust_extent_numpy(xy)
    return _robust_extent_compiled(xy, kernels)


def _kernels_for(points: np.ndarray) -> dict | None:
    """The compiled kernels where they take these points ((N, 3) float32 / float64), else None."""
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype not in (np.float32, np.float64):
        return None
    return _kernels.get()


def _coarse_grid(sample: np.ndarray, num_points: int) -> tuple[np.ndarray, float, float, int]:
    """(1st percentile, span, coarse cell size, cells per side) from an (M, 2) float64 sample of the points."""
    low, high = np.percentile(sample, [1, 99], axis=0)
    span = float((high - low).max())
    if not span > 0:  # (nearly) all points in one spot: the spot is the scene
        span = max(float(np.abs(low).max()) * 1e-6, 1e-6)
    # Coarse cells must be wider than the spacing of the points, or a sparse scene breaks into single points:
    # a surface of N points over the central box has a spacing of about sqrt(area / N).
    sides = high - low
    spacing = float(np.sqrt(max(sides[0], span * 1e-3) * max(sides[1], span * 1e-3) / num_points))
    cell = max(span / _COARSE_CELLS, 4 * spacing)
    num_cells = int(np.ceil(3 * span / cell)) + 1
    return low, span, cell, num_cells


def _scene_groups(counts: np.ndarray, num_cells: int, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(group of every coarse cell, whether each group is scene) from the (num_cells ** 2,) occupancy."""
    from scipy import ndimage

    groups, num_groups = ndimage.label(counts.reshape(num_cells, num_cells) > 0, structure=np.ones((3, 3), bool))
    groups = groups.ravel()
    points_per_group = np.bincount(groups, weights=counts, minlength=num_groups + 1)
    is_scene_group = points_per_group >= _MIN_COMPONENT_FRACTION * num_points
    is_scene_group[0] = False
    if not is_scene_group.any():  # no dense region at all: keep the most populated group
        is_scene_group[np.argmax(points_per_group[1:]) + 1] = True
    return groups, is_scene_group


def _robust_extent_numpy(xy: np.ndarray) -> tuple[float, float, float, float]:
    """robust_extent with numpy only."""
    xy = np.asarray(xy)[:, :2]
    # Percentiles of a strided sample (a scan's rows are spread over the whole view): same answer, 10x faster.
    sample = xy[:: max(1, len(xy) // 20000)].astype(np.float64)
    low, span, cell, num_cells = _coarse_grid(sample, len(xy))
    # Coarse binning only needs float32 (cells are far wider than its rounding); the extent itself is exact.
    # Column by column: reductions over 1-D arrays are several times faster than over axis 0 of (N, 2).
    x, y = xy[:, 0], xy[:, 1]
    scale = np.asarray(1 / cell, xy.dtype)
    col = np.floor((x - np.asarray(low[0] - span, xy.dtype)) * scale)
    row = np.floor((y - np.asarray(low[1] - span, xy.dtype)) * scale)
    inside = (col >= 0) & (col < num_cells) & (row >= 0) & (row < num_cells)
    all_inside = bool(inside.all())
    if not all_inside:
        x, y, col, row = x[inside], y[inside], col[inside], row[inside]
    flat = row.astype(np.int64) * num_cells + col.astype(np.int64)
    counts = np.bincount(flat, minlength=num_cells * num_cells)
    groups, is_scene_group = _scene_groups(counts, num_cells, len(xy))
    if not is_scene_group[1:].all():  # drop the stray groups' points (without strays: the plain bounding box)
        keep = is_scene_group[groups[flat]]
        x, y = x[keep], y[keep]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def _merge_bounds(counts: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-part coarse counts (P, C) and boxes (P, C, 4: x min, x max, y min, y max; unset where a part's count
    is 0) -> the whole cloud's (C,) counts and (C, 4) boxes."""
    if len(counts) == 1:
        return counts[0], bounds[0]
    has = (counts > 0)[..., None]
    low = np.where(has, bounds, np.inf).min(axis=0)
    high = np.where(has, bounds, -np.inf).max(axis=0)
    merged = np.stack([low[:, 0], high[:, 1], low[:, 2], high[:, 3]], axis=1).astype(bounds.dtype)
    return counts.sum(axis=0), merged


def _robust_extent_compiled(points: np.ndarray, kernels: dict,
                            finite: np.ndarray | None = None) -> tuple[float, float, float, float]:
    """robust_extent of the finite rows of (N, 3) float32 / float64 points (finite: their finite_rows, if
    known), in one compiled pass over the points and one over finite: the same sample, coarse cells and
    groups as _robust_extent_numpy on points[finite_rows(points)], and the extent from per-cell bounding
    boxes (min and max are exact, so it is the same bounding box)."""
    flat = np.ascontiguousarray(points).reshape(-1)
    if finite is None:
        finite = np.empty(len(points), dtype=np.bool_)
        num_points = int(kernels["finite_rows"](flat, finite))
    else:
        finite = np.ascontiguousarray(finite, dtype=np.bool_)
        num_points = int(np.count_nonzero(finite))
    if num_points == 0:
        raise InputError("points must contain at least one finite point, got none")
    step = max(1, num_points // 20000)
    if num_points == len(points):
        sample = points[::step, :2]
    else:  # the same rows as points[finite][::step], without copying the finite points
        index = np.empty(-(-num_points // step), dtype=np.int64)
        kernels["every_nth_true"](finite, step, index)
        sample = points[index, :2]
    low, span, cell, num_cells = _coarse_grid(sample.astype(np.float64), num_points)
    dtype = points.dtype.type
    parts = _kernels.num_parts(len(points))
    part_counts = np.zeros((parts, num_cells * num_cells), dtype=np.int64)
    part_bounds = np.empty((parts, num_cells * num_cells, 4), dtype=points.dtype)
    point_bounds = _kernels.part_bounds(len(points), parts)

    def coarse_part(part, start, stop):
        kernels["coarse_bounds"](flat[3 * start:3 * stop], dtype(low[0] - span), dtype(low[1] - span), dtype(1 / cell),
                                 dtype(num_cells), dtype(0), dtype(-1), num_cells, part_counts[part], part_bounds[part])

    _kernels.run_parts(coarse_part, point_bounds)
    counts, bounds = _merge_bounds(part_counts, part_bounds)
    groups, is_scene_group = _scene_groups(counts, num_cells, num_points)
    scene = bounds[(counts > 0) & is_scene_group[groups]]
    return (float(scene[:, 0].min()), float(scene[:, 1].max()), float(scene[:, 2].min()),
            float(scene[:, 3].max()))


def _check_scene_size(width: float, height: float, source: str) -> None:
    if max(width, height) > MAX_SCENE_EXTENT_M:
        raise UnitsError(
            f"the {source} spans {width:.4g} x {height:.4g} m, more than any robot cell's view "
            f"({MAX_SCENE_EXTENT_M:g} m); if the file is in millimetres give --units mm (or --units cm / inch), "
            "or crop it with --roi XMIN XMAX YMIN YMAX in metres")


def fit_grid(points: np.ndarray, *, pixel_size: float = 0.001, frame_size: int = 800, rule: str = "paper",
             roi: tuple[float, float, float, float] | None = None, finite: np.ndarray | None = None,
             max_pixel_size: float | None = None, max_frame_size: int | None = None) -> Grid:
    """The grid covering the robust XY extent of the finite points (or the roi), at the chosen pixel size
    (choose_pixel_size, with its frame growth where max_pixel_size and max_frame_size are given).

    points : (N, 3) float ndarray — metres, z up; NaN rows are ignored.
    roi : (x_min, x_max, y_min, y_max) metres, or None for the robust extent of the points (robust_extent:
        their bounding box without stray points).
    finite : (N,) bool, types.finite_rows(points), where the caller has it already (PointCloud.is_valid):
        saves a pass over the points.
    Raises UnitsError for a scene wider than MAX_SCENE_EXTENT_M, GridSizeError for more than MAX_GRID_CELLS
    cells, FrameFitError when the "auto" rule finds no listed size that fits the frame.

    >>> g = fit_grid(np.array([[0.0, 0.0, 0.0], [0.004, 0.002, 1.0]]), pixel_size=0.001, frame_size=32)
    >>> g.shape, g.origin_xy
    ((3, 5), (0.0, 0.0))
    """
    if roi is None:
        points = np.asarray(points)
        if finite is not None and np.shape(finite) != (len(points),):
            raise InputError(f"finite must have shape ({len(points)},), got {np.shape(finite)}")
        kernels = _kernels_for(points)
        if kernels is not None:  # NaN rows skipped in the kernels, not copied out
            x_min, x_max, y_min, y_max = _robust_extent_compiled(points, kernels, finite)
        else:
            is_finite = finite_rows(points) if finite is None else np.asarray(finite, dtype=bool)
            if not is_finite.any():
                raise InputError("points must contain at least one finite point, got none")
            x_min, x_max, y_min, y_max = _robust_extent_numpy(points if is_finite.all() else points[is_finite])
        source = "cloud"
    else:
        if len(roi) != 4 or not np.isfinite(np.asarray(roi, dtype=np.float64)).all():
            raise InputError(f"roi must be 4 finite numbers (x_min, x_max, y_min, y_max), got {roi}")
        x_min, x_max, y_min, y_max = (float(v) for v in roi)
        if not (x_max > x_min and y_max > y_min):
            raise InputError(f"roi must be (x_min, x_max, y_min, y_max) with max > min, got {roi}")
        source = "roi"
    _check_scene_size(x_max - x_min, y_max - y_min, source)
    size = choose_pixel_size((x_max - x_min, y_max - y_min), pixel_size=pixel_size, frame_size=frame_size, rule=rule,
                             max_pixel_size=max_pixel_size, max_frame_size=max_frame_size)
    shape = (_cells_needed(y_max - y_min, size), _cells_needed(x_max - x_min, size))
    if shape[0] * shape[1] > MAX_GRID_CELLS:
        raise GridSizeError(
            f"the {source} spans {x_max - x_min:.4g} x {y_max - y_min:.4g} m, which needs {shape[0]} x {shape[1]} "
            f"cells at {size * 1000:g} mm per pixel (at most {MAX_GRID_CELLS} allowed); give a larger "
            "--pixel-size, crop with --roi XMIN XMAX YMIN YMAX, or check --units")
    return Grid(origin_xy=(x_min, y_min), pixel_size=size, shape=shape)
