"""Bin localization on the scan itself: (N, 3) points (metres, world z up) -> BinDetection (the bin's
interior outline at rim level, its floor plane and outline, the support plane, an roi), or a flat work
surface when the scan holds no bin. The method step by step, and what it is measured to do, is in
docs/LOCALIZATION.md:

1. basins: on a coarse height image, the regions water poured into would fill (morphological
   reconstruction), at least the wall level deep; each one's floor is its lowest upward plane;
2. the basin under the view centre is the bin;
3. on a fine height image around it, rays out of the interior's convex hull find the rim top's inner and
   outer edges; the outline is the inner edges, robustly smoothed, with the outer edge less the rim width
   where a part leans on the wall or a dropout hides the inner edge;
4. the floor plane is refit on its points and set parallel to the rim when the rim is seen all round; its
   level, last, is the lowest layer of the medians of 2 cm patches of its points.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage

from binseg._checks import InputError
from binseg.localization.extent import robust_extent
from binseg.localization.plane import (angle_between_deg, compiled_kernels, fit_plane, plane_height, plane_tilt_deg, plane_z,
                                       upward_planes)
from binseg.types import Grid, finite_rows

KINDS = ("bin", "flat_surface")
#: Points used for detection; more only cost time (a 4 mm cell then holds several points).
MAX_DETECTION_POINTS = 60_000
#: Subsample points per height-image cell, on average over the view.
POINTS_PER_CELL = 2.0
#: Most height-image cells per side; the pixel grows for large views.
MAX_CELLS_PER_SIDE = 256
#: Upward planes tried as floors (sequential RANSAC, largest first): tables, room floor, rims and part
#: tops come before a small bin's floor in a wide view.
MAX_PLANES = 10
#: Bumped whenever detect_bin gives another result for the same points: training's frame cache keys on it
#: (binseg.training.dataset.cache_key). 2: the support under drafted walls and the noise-wide floor cut; 3: the
#: pockets that heaped parts split off a bin's opening join it (_enclosed_pockets); 4: the support under a wall is
#: looked for below the basin's contents (not the rim top beside it); 5: a rounded rectangle fitted to the rim edges
#: replaces the outline where it explains them (_boxy_outline); 6: the floor's level from its lowest layer of
#: patch medians (_patch_floor_level); 7: a second try where the first finds no bin or an unsure one, with wide
#: unseen patches at their border's highest height (SECOND_TRY_CONFIDENCE); 8: a cell lies below a basin's floor
#: where its highest point does, not its mean (_basin_floor); 9: a bin filling the view is outlined by the hull of
#: its interior and what lies below the rim next to it (_outline).
DETECTION_VERSION = 9
#: interior_mask keeps what lies no lower than this below the floor (metres), or FLOOR_CUT_SIGMAS times the
#: scan's noise when that is more.
FLOOR_CUT, FLOOR_CUT_SIGMAS = 0.005, 3.0


@dataclass(frozen=True, eq=False)
class BinDetection:
    """Where the bin is, in the cloud's frame (metres, z up).

    kind : "bin", or "flat_surface" when no walls enclose a floor (a table, a pallet): then the
        polygons outline the largest upward surface and rim_z is its height.
    floor_plane : (4,) float64 (a, b, c, d), unit normal up; height above it = a x + b y + c z + d.
    support_plane : (4,) plane the bin stands on (the table outside it), or None when none is in view.
    inner_polygon_xy : (V, 2) float64 CCW interior outline at rim level.
    floor_polygon_xy : (W, 2) float64 CCW outline of the visible floor.
    rim_z : rim height, world z. floor_z : floor height at the interior's centroid, world z.
    roi : (x_min, x_max, y_min, y_max) interior bounds plus the margin.
    confidence : 0..1, see diagnostics for its parts.
    noise : the scan's height noise (of the detection's coarse cells), metres; it widens the floor cut of
        interior_mask.
    diagnostics : wall height, spill level, plane count, floor fit residual, etc.
    """

    kind: str
    floor_plane: np.ndarray
    support_plane: np.ndarray | None
    inner_polygon_xy: np.ndarray
    floor_polygon_xy: np.ndarray
    rim_z: float
    floor_z: float
    roi: tuple[float, float, float, float]
    confidence: float = 0.0
    noise: float = 0.0
    diagnostics: dict = field(default_factory=dict)

    def interior_mask(self, points: np.ndarray, *, tolerance: float | None = None) -> np.ndarray:
        """(...) bool per point of a (..., 3) array: inside the interior outline and no lower than
        tolerance (metres) below the floor plane. NaN rows are False.
        tolerance : None: FLOOR_CUT, or FLOOR_CUT_SIGMAS times the noise when more. Parts lying on a floor
            that a noisy sensor sees mostly covered pull its level up (by 1-3 cm at 1-2 cm of noise), and a
            5 mm cut below that level would call the parts under it background whatever the network says."""
        if tolerance is None:
            tolerance = max(FLOOR_CUT, FLOOR_CUT_SIGMAS * float(self.noise))
        return interior_mask(points, self.inner_polygon_xy, self.floor_plane, tolerance=tolerance)

    @property
    def is_bin(self) -> bool:
        return self.kind == "bin"

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "floor_plane": [float(v) for v in self.floor_plane],
            "support_plane": None if self.support_plane is None else [float(v) for v in self.support_plane],
            "inner_polygon_xy": np.asarray(self.inner_polygon_xy, dtype=float).round(6).tolist(),
            "floor_polygon_xy": np.asarray(self.floor_polygon_xy, dtype=float).round(6).tolist(),
            "rim_z": float(self.rim_z),
            "floor_z": float(self.floor_z),
            "roi": [float(v) for v in self.roi],
            "confidence": float(self.confidence),
            "noise": float(self.noise),
            "diagnostics": json.loads(json.dumps(self.diagnostics, default=float)),
        }

    @classmethod
    def from_json(cls, record: dict, *, source: str = "detection") -> "BinDetection":
        from binseg.localization.cell import check_geometry_record

        fields = check_geometry_record(record, source=source)
        diagnostics = dict(record.get("diagnostics", {}))
        noise = record.get("noise", diagnostics.get("noise", 0.0))
        if not isinstance(noise, (int, float)) or isinstance(noise, bool) or not 0.0 <= noise < 1.0:
            raise InputError(f"{source}: noise must be a number of metres in 0..1, got {noise!r}")
        return cls(**fields, confidence=float(record.get("confidence", 0.0)), noise=float(noise),
                   diagnostics=diagnostics)


# --- geometry helpers shared with Cell -------------------------------------------------------------------

def polygon_area(polygon_xy: np.ndarray) -> float:
    """Signed area (positive = CCW), m^2."""
    x, y = np.asarray(polygon_xy, dtype=np.float64).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


#: Raster pixel of interior_mask's point-in-polygon test, metres: points within half of it of the outline
#: may fall on either side.
POLYGON_RASTER = 0.001


def interior_mask(points: np.ndarray, polygon_xy: np.ndarray, floor_plane: np.ndarray, *,
                  tolerance: float = 0.005) -> np.ndarray:
    """(...) bool per point of a (..., 3) array (metres, z up): inside polygon_xy ((V, 2), metres) and
    higher than floor_plane minus tolerance. NaN rows are False.

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    >>> points = np.array([[0.5, 0.5, 0.1], [0.5, 0.5, -0.1], [1.5, 0.5, 0.1], [np.nan, 0.0, 0.0]])
    >>> interior_mask(points, square, np.array([0.0, 0.0, 1.0, 0.0])).tolist()
    [True, False, False, False]
    """
    points = np.asarray(points)
    if points.shape[-1] != 3:
        raise InputError(f"points must have shape (..., 3), got {points.shape}")
    shape = points.shape[:-1]
    flat = points.reshape(-1, 3)
    polygon = np.asarray(polygon_xy, dtype=np.float64)
    low = polygon.min(axis=0)
    size = np.ceil((polygon.max(axis=0) - low) / POLYGON_RASTER).astype(int) + 1
    raster = np.zeros((size[1], size[0]), dtype=np.uint8)
    cv2.fillPoly(raster, [np.round((polygon - low) / POLYGON_RASTER).astype(np.int32)], 1)
    # Indices rather than chained boolean masks: segment() asks this of every workpiece point of a scan, and
    # each masked copy of the points cost as much as the test itself.
    index = np.flatnonzero(finite_rows(flat))
    finite = flat if len(index) == len(flat) else flat[index]
    col = np.floor((finite[:, 0].astype(np.float64) - low[0]) / POLYGON_RASTER + 0.5)
    row = np.floor((finite[:, 1].astype(np.float64) - low[1]) / POLYGON_RASTER + 0.5)
    candidates = np.flatnonzero((col >= 0) & (col < size[0]) & (row >= 0) & (row < size[1]))
    candidates = candidates[raster[row[candidates].astype(np.intp), col[candidates].astype(np.intp)] > 0]
    candidates = candidates[plane_height(floor_plane, finite[candidates]) > -tolerance]
    mask = np.zeros(len(flat), dtype=bool)
    mask[index[candidates]] = True
    return mask.reshape(shape)


# --- compiled kernels (binseg.localization._compiled) ---------------------------------------------------

def _flat_view(points: np.ndarray) -> np.ndarray | None:
    """The (3 N,) view of (N, 3) float32 / float64 points that the kernels read, or None (other dtypes)."""
    if points.dtype not in (np.float32, np.float64):
        return None
    return np.ascontiguousarray(points).reshape(-1)


# --- height images -------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _HeightImage:
    grid: Grid
    top: np.ndarray             # (rows, cols) float64 highest z per cell, NaN = no point
    mean: np.ndarray            # (rows, cols) float64 mean z per cell, NaN = no point
    points: np.ndarray          # (M, 3) float64 the points binned
    point_cell: np.ndarray      # (M,) flat cell of each point (-1 outside the grid)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        return self.grid.cell_centres()


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    flat = points.reshape(-1, 3)
    step = max(1, len(flat) // max_points)
    kernels, view = compiled_kernels(), _flat_view(flat)
    if kernels is not None and view is not None:
        out = np.empty((-(-len(flat) // step), 3), np.float64)
        return out[:kernels.subsample(view, step, out)]
    sample = flat[::step]
    return sample[finite_rows(sample)].astype(np.float64)


#: Cell sizes are multiples of this, metres, and grids start on multiples of their cell: a few stray
#: points that move the extent or the point count a little then leave the grid, and the detection, as
#: they are.
PIXEL_QUANTUM = 0.00025


def _grid_over(low_xy, high_xy, pixel: float) -> Grid:
    pixel = max(PIXEL_QUANTUM, round(pixel / PIXEL_QUANTUM) * PIXEL_QUANTUM)
    low = np.floor(np.asarray(low_xy, dtype=np.float64) / pixel) * pixel
    shape = (int(np.ceil((high_xy[1] - low[1]) / pixel)) + 1, int(np.ceil((high_xy[0] - low[0]) / pixel)) + 1)
    return Grid(origin_xy=(low[0] + pixel / 2, low[1] + pixel / 2), pixel_size=pixel, shape=shape)


def _pixel_for(xy: np.ndarray, low_xy, high_xy, points_per_cell: float) -> float:
    """Cell size at which the occupied part of the box holds about points_per_cell points a cell: the
    occupied area is measured on a histogram fine enough that a dense region fills its cells (views hold
    large regions without points: beyond a table edge, out of range, shadows)."""
    area = max(float(np.prod(np.asarray(high_xy) - np.asarray(low_xy))), 1e-9)
    probe = np.sqrt(4.0 * area / max(len(xy), 1))
    grid = _grid_over(low_xy, high_xy, probe)
    kernels = compiled_kernels()
    if kernels is not None and xy.dtype == np.float64:
        num_occupied = kernels.occupied_cells(xy, *grid.origin_xy, grid.pixel_size, *grid.shape)
    else:
        cell = grid.cells_of(xy)
        num_occupied = np.count_nonzero(np.bincount(cell[cell >= 0], minlength=grid.num_cells))
    occupied = num_occupied * probe ** 2
    return float(np.sqrt(points_per_cell * occupied / max(len(xy), 1)))


def _height_image(points: np.ndarray, grid: Grid) -> _HeightImage:
    """points : (M, 3) float64, finite."""
    kernels = compiled_kernels()
    if kernels is not None:
        cell = np.empty(len(points), np.int64)
        top, mean = np.empty(grid.shape), np.empty(grid.shape)
        kernels.height_image(points, *grid.origin_xy, grid.pixel_size, SPIKE_JUMP, cell, top, mean)
        return _HeightImage(grid=grid, top=top, mean=mean, points=points, point_cell=cell)
    cell = grid.cells_of(points)
    inside = cell >= 0
    index, z = cell[inside], points[inside, 2]
    count = np.bincount(index, minlength=grid.num_cells)
    total = np.bincount(index, weights=z, minlength=grid.num_cells)
    top = np.full(grid.num_cells, -np.inf)
    np.maximum.at(top, index, z)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(grid.shape)
    top = np.where(count > 0, top, np.nan).reshape(grid.shape)
    top = _drop_spikes(top)
    mean = np.where(np.isfinite(top), mean, np.nan)
    return _HeightImage(grid=grid, top=top, mean=mean, points=points, point_cell=cell)


#: A cell this much (metres) above all eight neighbours is a spike (see _drop_spikes).
SPIKE_JUMP = 0.02


def _drop_spikes(height: np.ndarray, *, jump: float = SPIKE_JUMP) -> np.ndarray:
    """Cells more than `jump` (metres) above all eight neighbours, or with no measured neighbour, become
    empty: one stray point per cell (a flying pixel, a reflection) would otherwise stand as a post."""
    ring = np.ones((3, 3), np.uint8)
    ring[1, 1] = 0
    neighbours = cv2.dilate(np.where(np.isfinite(height), height, -np.inf).astype(np.float32), ring)
    with np.errstate(invalid="ignore"):
        spike = np.isfinite(height) & ~(height <= neighbours + jump)
    return np.where(spike, np.nan, height)


def _cell_noise(mean: np.ndarray) -> float:
    """Robust spread (sigma, metres) of a cell's mean height about its neighbours': differences of
    horizontally adjacent cells on surfaces are noise, walls are few."""
    kernels = compiled_kernels()
    if kernels is not None:  # one pass, no (rows, cols) temporaries
        out = np.empty(mean.size, np.float64)
        size = np.abs(out[:kernels.neighbour_differences(mean, out)])
    else:
        difference = (mean[:, 1:] - mean[:, :-1]).ravel()
        size = np.abs(difference[np.isfinite(difference)])
    if len(size) < 10:
        return 0.0
    return float(1.4826 * np.median(size) / np.sqrt(2.0))


def _flat_cells(height: np.ndarray, pixel: float, *, noise: float, max_slope_deg: float = 30.0) -> np.ndarray:
    """(rows, cols) bool: measured cells whose measured 3x3 neighbours span less height than a
    max_slope_deg slope plus the noise allowance (empty neighbours are ignored, so holes keep floors flat)."""
    finite = np.isfinite(height)
    kernel = np.ones((3, 3), np.uint8)
    highest = cv2.dilate(np.where(finite, height, -np.inf).astype(np.float32), kernel)
    lowest = cv2.erode(np.where(finite, height, np.inf).astype(np.float32), kernel)
    with np.errstate(invalid="ignore", over="ignore"):
        return finite & (highest - lowest < 2 * pixel * np.tan(np.radians(max_slope_deg)) + noise)


def _above(image: _HeightImage, plane: np.ndarray, height: np.ndarray) -> np.ndarray:
    """(rows, cols) float64 height of each cell's (rows, cols) `height` above the plane."""
    x, y = image.grid.cell_centres()
    kernels = compiled_kernels()
    if kernels is not None and height.dtype == np.float64 and height.ndim == 2:
        out = np.empty(height.shape)
        kernels.above_plane(x, y, height, *(float(v) for v in plane), out)
        return out
    return (x[None, :] * plane[0] + y[:, None] * plane[1]) + height * plane[2] + plane[3]


# --- regions --------------------------------------------------------------------------------------------

_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
_SQUARE = np.ones((3, 3), np.uint8)


def _close(mask: np.ndarray) -> np.ndarray:
    """mask with one-cell gaps closed (a sparsely sampled rim stays a wall)."""
    closed = cv2.morphologyEx(mask.view(np.uint8), cv2.MORPH_CLOSE, _SQUARE, borderType=cv2.BORDER_REPLICATE)
    return mask | closed.astype(bool)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """mask with every region of ~mask that does not reach the image edge (4-connected) added."""
    num, labels = cv2.connectedComponents((~mask).view(np.uint8), connectivity=4)
    if num <= 1:
        return mask.copy()
    edge = np.zeros(num, dtype=bool)
    edge[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    edge[0] = True
    return mask | ~edge[labels]


def _dilate(mask: np.ndarray, iterations: int = 1, kernel=_SQUARE) -> np.ndarray:
    return cv2.dilate(mask.view(np.uint8), kernel, iterations=iterations).astype(bool)


def _erode(mask: np.ndarray, iterations: int = 1, kernel=_SQUARE, border: int = 0) -> np.ndarray:
    return cv2.erode(mask.view(np.uint8), kernel, iterations=iterations, borderType=cv2.BORDER_CONSTANT,
                     borderValue=border).astype(bool)


def _unseen_outside(height: np.ndarray, pixel: float, *, min_width: float = 0.03,
                    beyond_data: bool = False) -> np.ndarray:
    """(rows, cols) bool: wide regions without data that reach the image edge (beyond the field of view or
    the working range, the shadow of a table edge). They lead out of the view. Gaps narrower than
    min_width (metres) do not, nor do enclosed ones: a shadow inside a wall must not open the bin.
    beyond_data: only their cells outside the convex hull of the measured cells (see _candidates)."""
    missing = ~np.isfinite(height)
    radius = max(2, int(np.ceil(min_width / 2 / pixel)))
    core = _erode(missing, radius, border=1)   # beyond the image there is no data either
    padded = np.pad(core, 1, constant_values=True)
    num, labels = cv2.connectedComponents(padded.view(np.uint8), connectivity=4)
    reached = (labels == labels[0, 0])[1:-1, 1:-1] & core
    outside = _dilate(reached, radius) & missing
    if beyond_data and not missing.all():
        outside &= ~_data_hull(~missing)
    return outside


def _data_hull(measured: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: the cells inside the convex hull of the measured cells (the hull of each row's
    first and last measured cell: the same hull, from far fewer points)."""
    out = np.zeros(measured.shape, np.uint8)
    cv2.fillConvexPoly(out, cv2.convexHull(_row_ends(measured)), 1)
    return out.astype(bool) | measured


def _mask_outline(mask: np.ndarray, grid: Grid) -> np.ndarray:
    """(V, 2) CCW convex outline (metres) of a cell mask: the hull of its cells' corners (of each row's first
    and last cell: the cells between lie inside their hull)."""
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    cell_xy = _row_ends(mask).astype(np.float64)
    xy = (cell_xy[:, None, :] + corners[None]).reshape(-1, 2)
    hull = cv2.convexHull(xy.astype(np.float32), clockwise=False).reshape(-1, 2).astype(np.float64)
    simple = cv2.approxPolyDP(hull.astype(np.float32), 0.25, True).reshape(-1, 2).astype(np.float64)
    if len(simple) >= 3:
        hull = simple
    polygon = np.asarray(grid.origin_xy) + hull * grid.pixel_size
    return polygon[::-1] if polygon_area(polygon) < 0 else polygon


def _roi(polygon: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    low, high = polygon.min(axis=0) - margin, polygon.max(axis=0) + margin
    return float(low[0]), float(high[0]), float(low[1]), float(high[1])


# --- candidates -----------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Candidate:
    plane: np.ndarray
    region: np.ndarray          # (rows, cols) bool: the enclosed cells below the wall level, holes filled
    floor_cells: int
    wall_share: float           # share of the region's border that is wall (the rest: the view's edge)
    touches_edge: bool
    centre_distance: float      # metres from the view centre to the region (0 inside)


def _check_points(points) -> np.ndarray:
    points = np.asarray(points)
    if points.shape[-1] != 3 or points.ndim < 2:
        raise InputError(f"points must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(f"points must be numeric, got dtype {points.dtype}")
    return points


def view_centre(points: np.ndarray) -> np.ndarray:
    """(2,) XY where the sensor looks (see _view_centre) of (N, 3) or organized (H, W, 3) points."""
    points = _check_points(points)
    return _view_centre(points, _subsample(points, MAX_DETECTION_POINTS))


def _view_centre(points: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """(2,) XY where the sensor looks: the measured point nearest the image centre of an organized
    (H, W, 3) cloud (the optical axis; a camera is aimed at its bin), else the median of the points."""
    if points.ndim == 3 and points.shape[0] > 2 and points.shape[1] > 2:
        rows, cols = points.shape[:2]
        for radius in (0.02, 0.05, 0.1, 0.2):
            r0, r1 = int(rows * (0.5 - radius)), int(np.ceil(rows * (0.5 + radius)))
            c0, c1 = int(cols * (0.5 - radius)), int(np.ceil(cols * (0.5 + radius)))
            window = np.asarray(points[r0:r1, c0:c1], dtype=np.float64).reshape(-1, 3)
            window = window[finite_rows(window)]
            if len(window):
                return np.median(window[:, :2], axis=0)
    # Per column: np.median along axis 0 of the (N, 3) array partitions strided copies, twice as slow.
    return np.array([np.median(sample[:, 0]), np.median(sample[:, 1])])


def _row_ends(mask: np.ndarray) -> np.ndarray:
    """(2 R, 2) int32 (col, row) of each of the R rows' first and last cell of the mask: their convex hull is
    the mask's (and fills the same cells), from far fewer points."""
    rows = np.flatnonzero(mask.any(axis=1))
    first = np.argmax(mask[rows], axis=1)
    last = mask.shape[1] - 1 - np.argmax(mask[rows, ::-1], axis=1)
    return np.column_stack([np.concatenate([first, last]), np.concatenate([rows, rows])]).astype(np.int32)


def _hull_mask(mask: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: the cells inside the convex hull of the mask's cells."""
    hull = cv2.convexHull(_row_ends(mask))
    out = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool) | mask


def _fill_missing(top: np.ndarray, exits: np.ndarray, *, steps: int, fill_all: bool | str = False) -> np.ndarray:
    """top with each cell without data (not an exit) given the highest height around it, grown in from
    the measured cells `steps` times: a shadow beside a wall or a dropout on a rim takes the wall's height,
    a blotch on a floor the floor's. Cells still without data after that stay NaN, or with fill_all take
    the height of the nearest cell filled (one distance transform instead of many more steps), or with
    fill_all="highest" the highest height on the border of their patch (detect_bin's second try)."""
    height = np.where(exits, np.nan, top).astype(np.float32)
    kernels = compiled_kernels()
    if kernels is not None:
        kernels.grow_missing(height, exits, steps)
    for _ in range(0 if kernels is not None else steps):
        missing = ~np.isfinite(height) & ~exits
        if not missing.any():
            break
        # Replicated border: cv2.dilate's default constant border is the lowest float32, a finite height that
        # an edge cell without measured neighbours would take.
        grown = cv2.dilate(np.where(np.isfinite(height), height, -np.inf).astype(np.float32), _SQUARE,
                           borderType=cv2.BORDER_REPLICATE)
        height = np.where(missing & np.isfinite(grown), grown, height)
    known = np.isfinite(height)
    rest = ~known & ~exits
    if fill_all == "highest" and rest.any() and known.any():
        # Each wide unseen patch at the highest height on its border: a rim nearer than the sensor's near range
        # is unseen over decimetres, and its nearest heights (floor and support) would let the water out.
        num, patches = cv2.connectedComponents(rest.view(np.uint8), connectivity=8)
        border_label = cv2.dilate(patches.astype(np.float32), _SQUARE).astype(np.int32)
        on_border = known & (border_label > 0)
        value = np.full(num, np.nan, dtype=np.float32)
        np.fmax.at(value, border_label[on_border], height[on_border])
        height[rest] = value[patches[rest]]
    elif fill_all and rest.any() and known.any():
        # Each source (known) cell gets its own label; every other cell the label of its nearest source.
        _, labels = cv2.distanceTransformWithLabels((~known).view(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        value = np.zeros(int(labels.max()) + 1, dtype=np.float32)
        value[labels[known]] = height[known]
        height[rest] = value[labels[rest]]
    return height


def _spill_heights(top: np.ndarray, exits: np.ndarray) -> np.ndarray:
    """(rows, cols) float32: the height up to which water poured anywhere stays (morphological hole
    filling by reconstruction): the lowest level at which a 4-connected path leads from the cell to the
    image's edge or an exit (the unseen region beyond the view, cells without data). Beyond the image's
    edge the surface goes on at the edge cells' height."""
    height = np.where(np.isfinite(top), top, -np.inf).astype(np.float32)
    height[exits] = -np.inf
    marker = np.full_like(height, np.inf)
    for edge in (np.s_[0, :], np.s_[-1, :], np.s_[:, 0], np.s_[:, -1]):
        marker[edge] = height[edge]
    marker[~np.isfinite(height)] = -np.inf
    kernels = compiled_kernels()
    if kernels is not None:
        kernels.spill_heights(height, marker)
        return marker
    # Reconstruction by erosion: each pass lowers the water one cell further in from the ways out.
    for _ in range(4 * sum(height.shape)):
        before = marker
        for _ in range(8):
            marker = np.maximum(cv2.erode(marker, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf), height)
        if np.array_equal(before, marker):
            break
    return marker


#: Steepest bin floor, degrees from the world's horizontal: cells are levelled and the world frame is z up
#: (--extrinsics); a plane tilted more across floor and part tops is not a floor.
MAX_FLOOR_TILT_DEG = 6.0


def _pooled_spill_heights(top: np.ndarray, exits: np.ndarray) -> np.ndarray:
    """_spill_heights on the image max-pooled 2 x 2 (an eighth of the work; walls only thicken, so water
    spills no lower), back at full size."""
    kernels = compiled_kernels()
    if kernels is not None:
        out = np.empty(top.shape, np.float32)
        kernels.pooled_spill_heights(top, exits, out)
        return out
    rows, cols = top.shape
    padded_rows, padded_cols = rows + rows % 2, cols + cols % 2
    height = np.full((padded_rows, padded_cols), np.nan, dtype=np.float32)
    height[:rows, :cols] = np.where(exits, np.nan, top)
    blocks = height.reshape(padded_rows // 2, 2, padded_cols // 2, 2)
    exit_blocks = np.zeros((padded_rows, padded_cols), dtype=bool)
    exit_blocks[:rows, :cols] = exits
    exit_blocks = exit_blocks.reshape(padded_rows // 2, 2, padded_cols // 2, 2).all(axis=(1, 3))
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pooled = np.nanmax(blocks, axis=(1, 3))
    spill = _spill_heights(pooled, exit_blocks | ~np.isfinite(pooled))
    return np.repeat(np.repeat(spill, 2, axis=0), 2, axis=1)[:rows, :cols]


def _lowest_plane(xyz: np.ndarray, *, tolerance: float, min_cells: int, seed: int,
                  support: np.ndarray | None = None) -> np.ndarray | None:
    """The floor under parts among (N, 3) flat cell tops of a basin: of the upward planes that RANSAC
    finds among the cells in the lower part of the height spread, the one with the most inliers of those
    with (almost) nothing below them (a plane tilted across floor and part tops has floor below it),
    refit on its inliers. support : (M, 3) all measured cells of the basin (default: xyz), on which
    "below" is counted, as _candidates counts it: a floor that parts almost cover shows few flat cells, and
    a plane tilted across part tops can have few flat cells but many sloped ones (part edges, the floor
    between parts) below it."""
    if len(xyz) < min_cells:
        return None
    support = xyz if support is None else support
    low = xyz[xyz[:, 2] <= np.percentile(xyz[:, 2], 30) + 3 * tolerance]
    found = upward_planes(low, threshold=tolerance, min_inliers=max(3, min_cells // 2), max_planes=4, seed=seed,
                          max_tilt_deg=MAX_FLOOR_TILT_DEG, iterations=100, max_points=2000)
    best, best_key = None, None
    for plane, _ in found:
        height = plane_height(plane, xyz)
        inlier = np.abs(height) < tolerance
        if inlier.sum() < 3:
            continue
        plane = fit_plane(xyz[inlier])
        if plane_tilt_deg(plane) > MAX_FLOOR_TILT_DEG:
            continue
        height = plane_height(plane, xyz)
        below = int((plane_height(plane, support) < -2 * tolerance).sum())
        too_many = below > MAX_BELOW_SHARE * len(support)
        key = (too_many, below if too_many else 0, -int((np.abs(height) < tolerance).sum()))
        if best_key is None or key < best_key:
            best, best_key = plane, key
    # A floor mostly covered by parts leaves a few cells at its level, fewer than a plane tilted across
    # part tops holds: the level plane through the lowest cells (nothing well below it) competes, and wins
    # unless the tilted one holds half as many cells again.
    order = np.sort(xyz[:, 2])
    enough = max(8, min_cells // 4)
    counts = np.searchsorted(order, order + 2 * tolerance, side="right") - np.arange(len(order))
    lowest = int(np.argmax(counts >= enough)) if (counts >= enough).any() else None
    if lowest is not None:
        level_z = float(np.median(order[lowest:lowest + counts[lowest]]))
        level = np.array([0.0, 0.0, 1.0, -level_z])
        level_inliers = int((np.abs(xyz[:, 2] - level_z) < tolerance).sum())
        if best is None or best_key[0] or -best_key[2] < 1.5 * level_inliers:
            best = level
    return best


def _basin_floor(image: _HeightImage, region: np.ndarray, is_flat: np.ndarray, *, tolerance: float,
                 min_cells: int, seed: int) -> tuple[np.ndarray, int] | None:
    """(floor plane, its flat cells) of a basin, or None when it has no floor (too few cells on its lowest
    plane, or more than MAX_BELOW_SHARE of its cells below it). The support seen under a drafted wall
    (_support_under_wall) is left out first; only where no floor passes without it is it looked at (a
    bin so full that what shows of its floor lies in that band)."""
    x, y = image.grid.cell_centres()
    measured = np.isfinite(image.mean)
    under_wall = _support_under_wall(region, image, is_flat, tolerance=tolerance)
    for left_out in ((under_wall, np.zeros_like(region)) if under_wall.any() else (under_wall,)):
        rs, cs = np.nonzero(region & is_flat & ~left_out)
        judged = region & measured & ~left_out
        rm, cm = np.nonzero(judged)
        # Below the floor is where a cell's highest point is: the mean of a cell that straddles a drop (a rim, and
        # the room's floor seen beyond it by a long-range sensor, or flying pixels between them) lies between the two.
        tops = np.column_stack([x[cm], y[rm], image.top[rm, cm]])
        plane = _lowest_plane(np.column_stack([x[cs], y[rs], image.mean[rs, cs]]), tolerance=tolerance,
                              min_cells=min_cells, seed=seed, support=tops)
        if plane is None:
            continue
        above = _above(image, plane, image.mean)
        with np.errstate(invalid="ignore"):
            floor_cells = int((region & is_flat & ~left_out & (np.abs(above) < tolerance)).sum())
            below = int((plane_height(plane, tops) < -2 * tolerance).sum())
        if floor_cells >= max(8, min_cells // 4) and below <= MAX_BELOW_SHARE * max(int(judged.sum()), 1):
            return plane, floor_cells
    return None


def _candidates(image: _HeightImage, is_flat: np.ndarray, outside: np.ndarray, centre: np.ndarray, *,
                tolerance: float, level: float, min_area: float, min_cells: int, seed: int,
                unseen_fill: bool | str = True) -> list[_Candidate]:
    """Bin interiors: basins at least `level` deep (below the height at which water poured into them
    would spill out, see _spill_heights) holding min_cells flat cells on their lowest plane (the
    floor), min_area, at most MAX_BELOW_SHARE of their cells below that floor, and measured wall on at
    least MIN_WALL_SHARE of their border (the rest: the view's edge, unseen regions), the border taken
    past the cells without data next to the basin, as far as the fill reaches (half for cells without
    data beyond that)."""
    grid = image.grid
    pixel = grid.pixel_size
    rows, cols = grid.shape
    measured = np.isfinite(image.top)
    # Cells without data take the height around them: a shadow or a dropout is no way out of a bin, however
    # wide. An arm over the bin shadows floor and rim together, and that shadow can reach the image edge;
    # were it a way out, the bin's water would drain through it and only a pocket beside the arm would
    # stay. So the ways out are the unseen regions beyond the data (outside the convex hull of the
    # measured cells: beyond the field of view or the working range); what lies between measured cells is
    # unknown, and unknown is taken as no lower than around it.
    fill_steps = max(3, int(np.ceil(0.05 / pixel)))
    filled = _fill_missing(image.top, outside, steps=fill_steps, fill_all=unseen_fill)
    spill = _pooled_spill_heights(filled, outside | ~np.isfinite(filled))
    with np.errstate(invalid="ignore"):
        water = np.where(np.isfinite(filled), spill - filled, 0.0)
        flooded = water > tolerance
        deep = measured & (water >= level)
    num, labels = cv2.connectedComponents(flooded.view(np.uint8), connectivity=4)
    deep_counts = np.bincount(labels[deep], minlength=num)
    deep_counts[0] = 0
    x, y = grid.cell_centres()
    centre_cell = np.floor((centre - np.asarray(grid.origin_xy)) / pixel + 0.5).astype(int)
    image_edge = np.zeros(grid.shape, dtype=bool)
    image_edge[[0, -1], :] = image_edge[:, [0, -1]] = True
    found = []
    for label in np.flatnonzero(deep_counts >= min_cells):
        region = _fill_holes(labels == label)
        if region.sum() * pixel ** 2 < min_area:
            continue
        floor = _basin_floor(image, region, is_flat, tolerance=tolerance, min_cells=min_cells, seed=seed)
        if floor is None:
            continue
        plane, floor_cells = floor
        # The border is looked at past cells without data (up to the fill's reach): a wall seen from far
        # above or at a slant shadows the floor beside it, and the region then borders on that shadow
        # (filled at the rim's height) all round; what holds the water is the wall beyond it.
        reach = _reach_through_missing(region, ~measured & ~outside, fill_steps)
        ring = _dilate(reach, kernel=_CROSS) & ~reach
        with np.errstate(invalid="ignore"):
            on_wall = int((ring & measured & (_above(image, plane, image.top) >= level)).sum())
        on_edge = int((reach & image_edge).sum() + (ring & outside).sum())
        on_missing = int((ring & ~measured & ~outside).sum())
        share = on_wall / max(on_wall + on_edge + 0.5 * on_missing, 1)
        if share < MIN_WALL_SHARE:
            continue
        if 0 <= centre_cell[1] < rows and 0 <= centre_cell[0] < cols and region[centre_cell[1], centre_cell[0]]:
            distance = 0.0
        else:
            fr, fc = np.nonzero(region)
            distance = float(np.sqrt(np.min((x[fc] - centre[0]) ** 2 + (y[fr] - centre[1]) ** 2)))
        found.append(_Candidate(plane, region, floor_cells, share, on_edge > 0, distance))
    return found


#: Width (metres) of a basin's border band in which the support may show under a drafted wall (see
#: _support_under_wall; the support is looked for up to SUPPORT_REACH outside the basin).
OVERHANG_BAND = 0.06


def _support_under_wall(region: np.ndarray, image: _HeightImage, is_flat: np.ndarray, *,
                        tolerance: float) -> np.ndarray:
    """(rows, cols) bool: the region's cells within OVERHANG_BAND of its border at the height of the nearest
    flat cell outside it (within SUPPORT_REACH). A drafted wall leans out over what the bin stands on, and a
    camera looking at it from the side more steeply than the draft sees that support under the wall:
    inside the rim, below the floor, level with the table around the bin. They are no floor, and no part
    of the basin lies below its floor there."""
    pixel = image.grid.pixel_size
    # What the bin stands on lies below its contents; the flat rim tops beside the band (nearer than the
    # support, at a steep view) are no support.
    with np.errstate(invalid="ignore"):
        outside = ~region & is_flat & (image.mean < np.nanmedian(image.mean[region]))
    if not outside.any():
        return np.zeros_like(region)
    inside = cv2.distanceTransform(np.pad(region, 1).view(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1] * pixel
    band = region & np.isfinite(image.mean) & (inside <= OVERHANG_BAND)
    if not band.any():
        return band
    distance, (near_row, near_col) = ndimage.distance_transform_edt(~outside, return_indices=True)
    rows, cols = np.nonzero(band)
    level = image.mean[near_row[rows, cols], near_col[rows, cols]]
    under = (distance[rows, cols] * pixel <= SUPPORT_REACH) & (np.abs(image.mean[rows, cols] - level) < tolerance)
    out = np.zeros_like(region)
    out[rows[under], cols[under]] = True
    return out


def _reach_through_missing(region: np.ndarray, missing: np.ndarray, steps: int) -> np.ndarray:
    """(rows, cols) bool: the region grown (4-connected) into the `missing` cells next to it, at most
    `steps` cells (a geodesic dilation): the cells without data that lie between it and what is measured
    around it."""
    reach = region.copy()
    for _ in range(steps):
        grown = reach | (_dilate(reach, kernel=_CROSS) & missing)
        if np.array_equal(grown, reach):
            break
        reach = grown
    return reach


#: Least share of a candidate interior's border that is wall (the rest: the view's edge, unseen regions).
MIN_WALL_SHARE = 0.5
#: Most share of a candidate interior's measured cells that may lie below its floor plane.
MAX_BELOW_SHARE = 0.05
#: A candidate within this distance of the view centre counts as under it, metres (the median of the
#: points of an unorganized cloud is a rough estimate of where the camera looks).
CENTRE_SLACK = 0.05


def _choose(candidates: list[_Candidate], grid: Grid) -> _Candidate:
    """The bin the camera looks at: the basin under (or nearest to) the view centre, then the one with the
    most floor (a pocket between parts holds less of it than the bin around it)."""
    def key(c: _Candidate):
        return (max(c.centre_distance - CENTRE_SLACK, 0.0) // 0.05, -c.floor_cells)
    return min(candidates, key=key)


def _region_points(image: _HeightImage, region: np.ndarray) -> np.ndarray:
    """(K, 3) the binned points in the region's cells, in their order (one gather: the cell -1 of a point
    off the grid picks the False appended after the cells)."""
    return image.points[np.append(region.ravel(), False)[image.point_cell]]


def _floor_level(height: np.ndarray, tolerance: float) -> float:
    """The level of a floor among the heights (metres) of points near it: the densest height within
    +-tolerance (a histogram smoothed over a fifth of the tolerance).
    What lies near a floor is one-sided: parts lying on it, the fillet band where it curves up into the
    walls, a layer of part tops all stand above it, and only sensor noise reaches below. A mean or a median
    of the points within a band is pulled up by all of them (by a centimetre and more in a full bin seen by
    a noisy sensor); the mode of the floor's own points is not."""
    height = height[np.abs(height) < 2 * tolerance]
    if len(height) < 10:
        return float(np.median(height)) if len(height) else 0.0
    bin_width = tolerance / 20
    edges = np.arange(-2 * tolerance, 2 * tolerance + bin_width, bin_width)
    counts = ndimage.gaussian_filter1d(np.histogram(height, bins=edges)[0].astype(np.float64), 4.0, mode="constant")
    centres = (edges[:-1] + edges[1:]) / 2
    within = np.flatnonzero(np.abs(centres) <= tolerance)
    peak = int(within[np.argmax(counts[within])])
    level = float(centres[peak])
    if 0 < peak < len(counts) - 1:   # the parabola's vertex through the peak and its neighbours: no bin steps
        left, middle, right = counts[peak - 1:peak + 2]
        curvature = left - 2 * middle + right
        if curvature < 0:
            level += float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5)) * bin_width
    return level


def _refit_floor(points: np.ndarray, plane: np.ndarray, tolerance: float) -> tuple[np.ndarray, float]:
    """The plane refit on the points (the region's) of the floor, and their rms distance from it: three
    times, the points within the tolerance of the floor's level (_floor_level: its mode), then the plane
    moved to the level along its normal (the band's mean would still lean up toward
    the parts on the floor)."""
    near = np.zeros(len(points), dtype=bool)
    for _ in range(3):
        height = plane_height(plane, points)
        level = _floor_level(height, tolerance)
        near = np.abs(height - level) < tolerance
        if near.sum() < 3:
            break
        fitted = fit_plane(points[near])
        if plane_tilt_deg(fitted) > MAX_FLOOR_TILT_DEG:
            plane = np.append(plane[:3], plane[3] - level)
            break
        plane = fitted
    height = plane_height(plane, points)
    level = _floor_level(height, tolerance)
    plane = np.append(plane[:3], plane[3] - level)
    residual = height[near] - level if near.sum() else np.zeros(1)
    return plane, float(np.sqrt(np.mean(residual ** 2)))


#: Side of the floor patches (metres) and least points in one, for _patch_floor_level.
FLOOR_PATCH, FLOOR_PATCH_POINTS = 0.02, 8
#: A layer of patches is the floor's when it is the lowest with at least this share of the densest layer's density.
FLOOR_LAYER_SHARE = 0.3


def _patch_floor_level(points: np.ndarray, plane: np.ndarray, tolerance: float) -> float | None:
    """The floor's level above `plane` (metres) from patches of its points, or None when too few patches
    hold enough points: per FLOOR_PATCH square the median height, then the lowest dense layer of those
    medians (a smoothed histogram of them, bandwidth the noise of a patch median) is the floor's.
    Under a centimetre of sensor noise, the floor's points and those of thin parts lying on it form one
    broad hump whose mode lies between the two (_floor_level): a patch median is some sqrt(n) times less
    noisy, so the floor between the parts and the parts' tops separate into layers, and parts only ever
    lie above the floor."""
    height = plane_height(plane, points)
    mode = _floor_level(height, tolerance)
    # Below the mode only noise reaches (the support seen under a drafted wall lies 5 cm and more below).
    keep = (height > mode - 1.5 * tolerance) & (height < mode + 2.0 * tolerance)
    height, xy = height[keep], points[keep, :2]
    if len(height) < 5 * FLOOR_PATCH_POINTS:
        return None
    cell = np.floor((xy - xy.min(axis=0)) / FLOOR_PATCH).astype(np.int64)
    key = cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1]
    # One sort by patch, then by height within it: the height's rank in [0, 1) rides on the patch number.
    low, span = float(height.min()), float(np.ptp(height)) * 1.001 + 1e-12
    order = np.argsort(key + (height - low) / span)
    sorted_key, sorted_height = key[order], height[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_key[1:] != sorted_key[:-1]]))
    counts = np.diff(np.append(starts, len(order)))
    medians = 0.5 * (sorted_height[starts + (counts - 1) // 2] + sorted_height[starts + counts // 2])
    spread = 1.4826 * float(np.median(np.abs(sorted_height - np.repeat(medians, counts))))
    full = counts >= FLOOR_PATCH_POINTS
    if full.sum() < 5:
        return None
    medians = medians[full]
    bandwidth = max(1.25 * spread / np.sqrt(float(np.median(counts[full]))), 0.0005)
    step = bandwidth / 4
    edges = np.arange(medians.min() - 3 * bandwidth, medians.max() + 3 * bandwidth + step, step)
    density = ndimage.gaussian_filter1d(np.histogram(medians, bins=edges)[0].astype(np.float64), 4.0, mode="constant")
    centres = (edges[:-1] + edges[1:]) / 2
    inner = density[1:-1]
    peaks = np.flatnonzero((inner >= density[:-2]) & (inner > density[2:]) & (inner > 0)) + 1
    if not len(peaks):
        return None
    lowest = peaks[density[peaks] >= FLOOR_LAYER_SHARE * density[peaks].max()].min()
    layer = np.abs(medians - centres[lowest]) < 2 * bandwidth
    return float(np.median(medians[layer])) if layer.any() else float(centres[lowest])


#: Least rim cells, and least share of the rays that found the rim, for the rim's plane to set the floor's
#: tilt (a bin whose walls leave the view has no rim in view: the tops of its walls are no plane).
MIN_RIM_CELLS, MIN_RIM_COVERAGE = 50, 0.5


def _level_with_rim(region_points: np.ndarray, plane: np.ndarray, rim_points: np.ndarray, *,
                    tolerance: float) -> np.ndarray:
    """The floor parallel to the rim: a bin's floor and rim are parallel, and the rim, seen all round,
    sets the tilt better than a floor that parts mostly cover. The rim plane is fit to the cells found at
    rim height (trimmed twice), the floor height is the median of the floor points along its normal.
    The floor fit stays when the rim is seen too little or disagrees by more than MAX_FLOOR_TILT_DEG."""
    if len(rim_points) < MIN_RIM_CELLS:
        return plane
    rim = fit_plane(rim_points)
    for band in (3 * tolerance, tolerance):
        near = np.abs(plane_height(rim, rim_points)) < band
        if near.sum() < MIN_RIM_CELLS:
            return plane
        rim = fit_plane(rim_points[near])
    if angle_between_deg(rim, plane) > MAX_FLOOR_TILT_DEG:
        return plane
    return _floor_along(region_points, plane, rim[:3], tolerance=tolerance)


def _floor_along(region_points: np.ndarray, plane: np.ndarray, normal: np.ndarray, *, tolerance: float) -> np.ndarray:
    """The floor plane with the given unit normal, at the level of the floor's points (those within
    2 tolerance of `plane`) along it: their mode (see _floor_level), not their median. `plane` when too
    few points are near it."""
    floor = region_points[np.abs(plane_height(plane, region_points)) < 2 * tolerance]
    if len(floor) < 3:
        return plane
    offset = -float(np.median(floor @ normal))
    level = _floor_level(floor @ normal + offset, tolerance)
    return np.append(normal, offset - level)


#: The support is looked for this far around the bin, metres.
SUPPORT_REACH = 0.15


def _support_plane(image: _HeightImage, floor_plane: np.ndarray, region: np.ndarray, is_flat: np.ndarray, *,
                   tolerance: float, min_cells: int, seed: int) -> np.ndarray | None:
    """The plane the bin stands on: the largest upward plane among the flat cells around the bin
    (within SUPPORT_REACH) lower than its floor; None when none is in view."""
    around = _dilate(region, int(np.ceil(SUPPORT_REACH / image.grid.pixel_size))) & ~_dilate(region, 2) & is_flat
    with np.errstate(invalid="ignore"):
        around &= _above(image, floor_plane, image.mean) < -2 * tolerance
    rows, cols = np.nonzero(around)
    if len(rows) < min_cells:
        return None
    x, y = image.grid.cell_centres()
    found = upward_planes(np.column_stack([x[cols], y[rows], image.mean[rows, cols]]), threshold=tolerance,
                          min_inliers=min_cells, max_planes=1, seed=seed, iterations=100, max_points=2000)
    return found[0][0] if found else None


# --- the outline at rim level ---------------------------------------------------------------------------

#: Points per cell of the fine height image that places the outline; cells no smaller than this, metres.
FINE_POINTS_PER_CELL = 1.5
MIN_FINE_PIXEL = 0.002
#: Most points the fine image reads (the roi of the interior, evenly strided).
MAX_FINE_POINTS = 60_000
#: Steepest wall draft the outline search allows for, degrees: the rim edge lies at most
#: (rim - level) * tan(MAX_DRAFT_DEG) beyond the interior at the wall level (plus wall and rim).
MAX_DRAFT_DEG = 25.0


@dataclass(frozen=True, eq=False)
class _Outline:
    polygon: np.ndarray         # (V, 2) CCW, metres
    rim_height: float           # metres above the floor plane
    rim_coverage: float         # share of the low interior's border with a rim edge found beyond it
    pixel: float
    interior_low: np.ndarray    # on grid
    grid: Grid
    rim_points: np.ndarray      # (M, 3) tops of the cells found at rim height (x, y, z), metres


def _near_points(points: np.ndarray, low, high, max_points: int) -> np.ndarray:
    flat = points.reshape(-1, 3)
    stride = max(1, len(flat) // (4 * max_points))
    kernels, view = compiled_kernels(), _flat_view(flat)
    if kernels is not None and view is not None:
        return kernels.near_points(view, stride, float(low[0]), float(low[1]), float(high[0]), float(high[1]),
                                   max_points)
    flat = flat[::stride]
    x, y, z = flat[:, 0], flat[:, 1], flat[:, 2]
    with np.errstate(invalid="ignore"):
        near = (x >= low[0]) & (x <= high[0]) & (y >= low[1]) & (y <= high[1]) & np.isfinite(z)
    # The strided indices first: copying every near point only to drop most of them costs a pass.
    index = np.flatnonzero(near)
    return flat[index[:: max(1, len(index) // max_points)]].astype(np.float64)


def _in_box(points: np.ndarray, low, high) -> np.ndarray:
    """The rows of (N, 3) float64 points with low <= (x, y) <= high, in their order."""
    kernels = compiled_kernels()
    if kernels is not None:  # _near_points' kernel: one pass, no masks
        return kernels.near_points(points.reshape(-1), 1, float(low[0]), float(low[1]), float(high[0]),
                                   float(high[1]), len(points) + 1)
    x, y = points[:, 0], points[:, 1]
    return points[(x >= low[0]) & (x <= high[0]) & (y >= low[1]) & (y <= high[1])]


def _running_median(position: np.ndarray, values: np.ndarray, valid: np.ndarray, half_width: float,
                    period: float) -> np.ndarray:
    """The running median over +-half_width of the valid values along a closed curve whose samples lie at
    increasing `position` (arc length, `period` round), the invalid ones interpolated between their
    valid neighbours first. Computed on a resampling at even spacing (a fixed-width median filter)."""
    where = np.flatnonzero(valid)
    if len(where) == 0:
        return np.zeros(len(values))
    at = position[where]
    padded_at = np.concatenate([at - period, at, at + period])
    padded_values = np.tile(values[where], 3)
    spacing = max(period / max(len(values), 1), 1e-6)
    even = np.arange(0.0, period, spacing)
    filled = np.interp(even, padded_at, padded_values)
    size = max(1, int(round(2 * half_width / spacing)) | 1)
    smoothed = ndimage.median_filter(filled, size=size, mode="wrap")
    return np.interp(position, np.concatenate([even - period, even, even + period]), np.tile(smoothed, 3))


def _outline(points: np.ndarray, coarse: Grid, region: np.ndarray, plane: np.ndarray, *, level: float,
             noise: float, rim_margin: float, touches_edge: bool, sample_points: np.ndarray) -> _Outline | None:
    """The interior outline at rim level, on a fine height image of the points around the coarse region.

    1. the interior at the wall level: the cells below `level` above the floor plane that the coarse
       region reaches without crossing a wall (parts split it; holes filled);
    2. beyond each border cell of it, over the wall that touches it, the rim edge: the nearest cell at least
       rim - margin high, the rim being the median over the border of the highest wall cell beyond each
       border cell. Beyond a broken rim piece no cell is that high, and cells well above the rim (a gripper
       over it) block the search: no edge there;
    3. the edges as signed distances from the rounded convex hull of the interior, along it: a running
       median over a few centimetres rejects flying pixels, gaps take their neighbours' distances, and
       where the view's edge cuts the bin the outline follows the interior. Bins are convex or nearly
       (a crushed corner, a soft tote's bulge), which the distances follow."""
    pixel = coarse.pixel_size
    rs, cs = np.nonzero(region)
    x, y = coarse.cell_centres()
    low = np.array([x[cs.min()], y[rs.min()]]) - pixel
    high = np.array([x[cs.max()], y[rs.max()]]) + pixel
    flat = points.reshape(-1, 3)
    # The rim height from the detection subsample (already at hand), then one pass over the cloud.
    sample = _in_box(sample_points, low - 0.05, high + 0.05)
    rim_guess = float(np.percentile(plane_height(plane, sample), 95)) if len(sample) > 20 else 0.5
    # Search width: a wall drafted MAX_DRAFT_DEG from `level` to the rim, parts lying against it, wall
    # and rim tops, two cells.
    reach = max(rim_guess - level, 0.0) * np.tan(np.radians(MAX_DRAFT_DEG)) + 0.12 + 2 * pixel
    near = _near_points(flat, low - reach, high + reach, MAX_FINE_POINTS)
    if len(near) < 100:
        return None
    fine_pixel = max(MIN_FINE_PIXEL, _pixel_for(near[:, :2], low - reach, high + reach, FINE_POINTS_PER_CELL))
    fine_pixel = min(fine_pixel, pixel)
    grid = _grid_over(low - reach, high + reach, fine_pixel)
    fine_pixel = grid.pixel_size
    image = _height_image(near, grid)
    surface = _fill_holes_in_surfaces(image.top, steps=HOLE_STEPS)
    raw_above = _above(image, plane, surface)
    # For the wall mask, cells a sparse sampling left empty take their highest neighbour: a gap between
    # two rim points must not let the interior out.
    missing = ~np.isfinite(image.top)
    dilated = cv2.dilate(np.where(missing, -np.inf, image.top).astype(np.float32), _SQUARE)
    above = _above(image, plane, np.where(missing & np.isfinite(dilated), dilated, image.top))
    with np.errstate(invalid="ignore"):
        wall = _close(np.isfinite(above) & (above >= level))
    fx, fy = grid.cell_centres()
    core = _erode(region, 1)
    if not core.any():
        core = region
    # The coarse cell of each fine one, per column and per row (the grids are axis-aligned): Grid.cells_of
    # on every fine centre would cost a pass over the whole fine image.
    coarse_col = coarse.cells_of(np.column_stack([fx, np.full(len(fx), coarse.origin_xy[1])]))
    coarse_row = coarse.cells_of(np.column_stack([np.full(len(fy), coarse.origin_xy[0]), fy])) // coarse.shape[1]
    seed = np.zeros(grid.shape, dtype=bool)
    cols_in, rows_in = np.flatnonzero(coarse_col >= 0), np.flatnonzero(coarse_row >= 0)
    if len(rows_in) and len(cols_in):
        # Both are ranges (a coarse cell is monotone in a fine centre): slices, not np.ix_.
        seed[rows_in[0]:rows_in[-1] + 1, cols_in[0]:cols_in[-1] + 1] = (
            core.take(coarse_row[rows_in], axis=0).take(coarse_col[cols_in], axis=1))
    outside = _unseen_outside(image.top, fine_pixel)
    num, labels = cv2.connectedComponents((np.isfinite(above) & ~wall).view(np.uint8), connectivity=4)
    seed_counts = np.bincount(labels[seed & ~wall], minlength=num)
    seed_counts[0] = 0
    if not seed_counts.any():
        return None
    interior = _fill_holes((seed_counts >= max(1, 0.01 * seed_counts.max()))[labels])
    with np.errstate(invalid="ignore"):
        enclosing = wall & ~(raw_above > rim_guess + ENCLOSURE_SLACK)
    interior = _enclosed_pockets(interior, enclosing, np.isfinite(above) & ~wall, raw_above, level=level,
                                 noise=noise)
    reaches_edge = bool(interior[0].any() or interior[-1].any() or interior[:, 0].any() or interior[:, -1].any())
    if reaches_edge and not touches_edge:
        return None  # the fine image let the interior out (a gap in a thin wall): keep the coarse outline
    # 2. Rays out of the interior's convex hull, along its normals (a part lying against a wall lies
    # inside the hull, so the rays beyond it still run over the wall to the rim).
    hull = _hull_mask(interior)
    step = 0.75 * fine_pixel
    # A ray every RAY_SPACING cells along the hull's sides, probes every 0.75 cell along each ray.
    curve, normals = _rounded_hull(hull, grid, HULL_ROUNDING, RAY_SPACING * fine_pixel)
    # The hull runs over its cells' outer corners, and a cell straddling the rim edge that caught only
    # floor points counts as interior: start the rays RAY_INSET cells inside it.
    start_back = HULL_ROUNDING + RAY_INSET * fine_pixel
    origins = curve - start_back * normals
    t = np.arange(0.0, reach, step)
    cell = _ray_cells(grid, origins, normals, t)                                   # (K, T)
    on_grid = cell >= 0
    cell = np.maximum(cell, 0)
    values = np.where(on_grid, raw_above.ravel()[cell], np.nan)
    # The outside: lower than the floor (the support outside a bin lies below its floor by the floor's
    # thickness, floor left between a part and the wall does not) and reaching the image's edge or wide
    # (noisy floor cells are lone).
    with np.errstate(invalid="ignore"):
        low = cv2.medianBlur(np.nan_to_num(raw_above, nan=0.0).astype(np.float32), 3) < -max(0.4 * level, 2.0 * noise)
    low &= ~hull
    num_low, low_labels = cv2.connectedComponents(low.view(np.uint8), connectivity=8)
    is_exterior = np.zeros(num_low, dtype=bool)
    is_exterior[np.concatenate([low_labels[0], low_labels[-1], low_labels[:, 0], low_labels[:, -1]])] = True
    is_exterior |= np.bincount(low_labels.ravel(), minlength=num_low) * fine_pixel ** 2 >= 0.01
    is_exterior[0] = False
    exterior = is_exterior[low_labels].ravel()[cell] & on_grid
    view_edge = np.zeros(grid.shape, dtype=bool)
    view_edge[[0, -1], :] = view_edge[:, [0, -1]] = True
    # The unseen region beyond the view only where the coarse interior met it (elsewhere an unseen patch
    # is a dropout or a shadow beside the bin).
    leaves_view = (_dilate(view_edge | (outside if touches_edge else False), 2).ravel()[cell] | ~on_grid)
    index = np.arange(len(t))[None, :]
    count = len(t)
    wall_start, wall_end, highest = _wall_runs(values, exterior, level)
    walled = np.isfinite(highest)
    if walled.sum() < 10:
        return None
    margin = max(rim_margin, 3.0 * noise)
    occluder = max(0.02, 4.0 * noise)
    # The highest cell of a noisy run lies above the rim top by a few sigma: the rim is the median of the
    # run cells near the median highest one (the rim top holds most of them).
    rough = float(np.median(highest[walled]))
    near_top = _run_values_within(values, wall_start, wall_end, rough - 2 * margin, rough + occluder)
    rim = float(np.median(near_top)) if len(near_top) else rough
    # Only what lies beyond the last cell far above the rim (a part standing out, a gripper) counts.
    last_high, at_rim, inner, outer = _rim_runs(values, wall_start, wall_end, rim - margin, rim + occluder)
    seen = inner < count
    # The rim top's outer edge is its last cell at rim height, and a part leaning on the wall as high as
    # the rim moves the first one in, never the last. So the rim's inner edge is also the outer outline
    # (robust, see _polygon_from_offsets) taken in by the rim top's width, measured square to that outline
    # from the rays with nothing in front of the rim; rays that reach rim height well before it (a part)
    # or past something far above the rim take it. Where the whole width is not seen past such an object
    # the rim may lie under it and the ray tells nothing.
    clear = seen & (last_high < 0)
    # Rays that leave the view before any wall: the outline follows the interior there (the outer outline
    # lies a rim width beyond it, as if a rim were there).
    opens = ~walled & (_first(leaves_view) < wall_start)
    rough_width = float(np.median(outer[clear] - inner[clear])) * step if clear.any() else 0.0
    outer_offsets = np.where(seen, outer * step - start_back,
                             np.where(opens, rough_width - HULL_ROUNDING, np.nan))
    if np.isfinite(outer_offsets).sum() < 10:
        return None
    outer_polygon = _polygon_from_offsets(curve, normals, outer_offsets, step)
    mask = np.zeros(grid.shape, np.uint8)
    cv2.fillPoly(mask, [np.round((outer_polygon - np.asarray(grid.origin_xy)) / fine_pixel).astype(np.int32)], 1)
    to_outside = cv2.distanceTransform(mask, cv2.DIST_L2, 5) * fine_pixel
    depth_in = np.where(on_grid, to_outside.ravel()[cell], 0.0)            # (K, T) distance inside the outline
    inner_depth = depth_in[np.arange(len(curve)), np.minimum(inner, count - 1)]
    width = float(np.median(inner_depth[clear])) if clear.any() else 0.0
    from_outer = _first((depth_in <= width + fine_pixel / 2) & (index <= outer[:, None]))
    slack = max(0.006, margin) / step
    # Rays that see less of the rim top than its width (its inner part lies in a dropout) also take the
    # outer edge less the width.
    narrow = seen & ((outer - inner) * step < width - max(0.006, margin))
    pushed_in = seen & ((inner < from_outer - slack) | (last_high >= 0) | narrow)
    seen &= (last_high < 0) | (outer - last_high >= width / step + 2)
    # At a step (a vertical wall, a rim over the floor) the cell before the first one at rim height holds
    # some rim too, but, sampled sparsely, often no rim point: the edge lies STEP_BIAS cells before.
    previous = values[np.arange(len(curve)), np.clip(inner - 1, 0, count - 1)]
    with np.errstate(invalid="ignore"):
        step_edge = (inner >= 1) & ~(previous >= rim - max(0.02, 3 * margin))
    edge = np.where(pushed_in, from_outer, inner) * step + np.where(step_edge & ~pushed_in, -STEP_BIAS, 0.0) * fine_pixel
    offsets = np.where(seen, edge - start_back, np.where(opens, -HULL_ROUNDING, np.nan))
    if np.isfinite(offsets).sum() < 10:
        return None
    polygon = _polygon_from_offsets(curve, normals, offsets, step)
    # The sorted distinct cells, as np.unique gives them, by marking the grid (no sort).
    rim_mark = np.zeros(grid.num_cells, dtype=bool)
    rim_mark[cell[at_rim & seen[:, None]]] = True
    rim_cells = np.flatnonzero(rim_mark)
    rim_points = np.column_stack([fx[rim_cells % grid.shape[1]], fy[rim_cells // grid.shape[1]],
                                  surface.ravel()[rim_cells]])
    coverage = float(seen[walled].mean())
    if coverage >= BOX_MIN_COVERAGE:  # _boxy_outline refuses fewer than 20 edges itself
        edges = curve[seen] + normals[seen] * offsets[seen][:, None]
        boxy = _boxy_outline(edges, polygon, tolerance=max(0.006, margin), step=step)
        polygon = polygon if boxy is None else boxy
    if touches_edge and coverage < MIN_RIM_COVERAGE:
        # The walls leave the view before a rim comes (a bin filling the view): the rim edges found are the
        # tops of the walls where the view ends, no outline. The interior at the wall level is.
        # Parts split it: its convex hull (bins are convex) holds them. Parts lying along a wall can cover every
        # floor cell there, so the hull takes in what lies below the rim next to the interior too: parts lower
        # than the rim, up to the walls that reach it.
        with np.errstate(invalid="ignore"):
            below_rim = np.isfinite(above) & (raw_above < rim - margin)
        num_b, labels_b = cv2.connectedComponents(below_rim.view(np.uint8), connectivity=4)
        keep = np.zeros(num_b, bool)
        keep[np.unique(labels_b[interior & below_rim])] = True
        keep[0] = False
        polygon = _mask_outline(interior | keep[labels_b], grid)
    return _Outline(polygon=polygon, rim_height=rim, rim_coverage=coverage, pixel=fine_pixel,
                    interior_low=interior, grid=grid, rim_points=rim_points)


def _rim_guess(above: np.ndarray, region: np.ndarray, pixel: float) -> float:
    """A high percentile of the heights above the floor around a region (its box and 5 cm): the rim, or the
    top of the parts heaped in the bin."""
    rows, cols = np.nonzero(region)
    pad = int(np.ceil(0.05 / pixel))
    box = above[max(rows.min() - pad, 0):rows.max() + pad + 1, max(cols.min() - pad, 0):cols.max() + pad + 1]
    values = box[np.isfinite(box)]
    return float(np.percentile(values, 95)) if len(values) > 20 else 0.5


def _with_enclosed_pockets(image: _HeightImage, region: np.ndarray, plane: np.ndarray, *, level: float,
                           noise: float) -> np.ndarray:
    """The coarse region with the pockets that its walls enclose (_enclosed_pockets), so that the fine
    outline image covers the whole opening of a bin that heaped parts split. Only measured walls enclose:
    a shadow between two bins must not join them."""
    above = _above(image, plane, image.top)
    measured = np.isfinite(above)
    with np.errstate(invalid="ignore"):
        wall = _close(measured & (above >= level))
        enclosing = wall & ~(above > _rim_guess(above, region, image.grid.pixel_size) + ENCLOSURE_SLACK)
    return _fill_holes(_enclosed_pockets(region, enclosing, measured & ~wall, above, level=level, noise=noise))


#: Wall cells this far above the rim guess (a robot arm crossing the wall, not a heap of parts) enclose no pocket.
ENCLOSURE_SLACK = 0.05


def _enclosed_pockets(interior: np.ndarray, wall: np.ndarray, below: np.ndarray, above: np.ndarray, *,
                      level: float, noise: float) -> np.ndarray:
    """The interior with the other pockets that the same walls enclose. Parts heaped above the wall level
    (a full shallow tray) split a bin's opening into pockets, and the coarse basin is only one of them: the
    pockets that the wall components touching the interior enclose (their holes) belong to it. Pockets
    mostly lower than the floor (the support seen beside the bin) do not."""
    num, labels = cv2.connectedComponents(wall.view(np.uint8), connectivity=8)
    touching = np.zeros(num, dtype=bool)
    touching[labels[_dilate(interior) & wall]] = True
    touching[0] = False
    if not touching.any():
        return interior
    walls = touching[labels]
    pockets = _fill_holes(walls | interior) & ~walls & below & ~interior
    if not pockets.any():
        return interior
    num_pockets, pocket_labels = cv2.connectedComponents(pockets.view(np.uint8), connectivity=4)
    with np.errstate(invalid="ignore"):
        low = (above < -max(0.4 * level, 2.0 * noise)).ravel()
    low_share = np.bincount(pocket_labels.ravel(), weights=low, minlength=num_pockets) / np.maximum(
        np.bincount(pocket_labels.ravel(), minlength=num_pockets), 1)
    # A pocket holds at least one cell whose neighbours are all in it: a hole in the wall band itself (a
    # dropout, a noisy cell on a thick wall) is no pocket, and would pull the interior's hull over the wall.
    cored = np.zeros(num_pockets, dtype=bool)
    cored[pocket_labels[_erode(pockets, 1)]] = True
    keep = (low_share < 0.5) & cored
    keep[0] = False
    return interior | keep[pocket_labels]


def _ray_cells(grid: Grid, origins: np.ndarray, directions: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(K, T) Grid.cells_of of the probes origins[k] + t[j] * directions[k] (metres; -1 off the grid)."""
    kernels = compiled_kernels()
    if kernels is not None:  # no (K, T, 2) array of probes, and one pass instead of cells_of's ten
        cell = np.empty((len(origins), len(t)), np.int64)
        kernels.ray_cells(origins, directions, t, *grid.origin_xy, grid.pixel_size, *grid.shape, cell)
        return cell
    probes = origins[:, None, :] + t[None, :, None] * directions[:, None, :]      # (K, T, 2)
    return grid.cells_of(probes.reshape(-1, 2)).reshape(len(origins), len(t))


def _first(condition: np.ndarray) -> np.ndarray:
    """(K,) the index of each row's first True of a (K, T) bool array, T where it has none."""
    return np.where(condition.any(axis=1), np.argmax(condition, axis=1), condition.shape[1])


def _wall_runs(values: np.ndarray, exterior: np.ndarray, level: float):
    """Per ray of the (K, T) heights above the floor (NaN: off the grid or no data) and exterior cells:
    (wall_start: its first probe at least `level` high, T if none; wall_end: its first exterior probe beyond
    that, T if none; highest: the highest finite height from wall_start to before wall_end, -inf if none)."""
    kernels = compiled_kernels()
    if kernels is not None:  # one pass along each ray instead of a dozen over the (K, T) arrays
        wall_start, wall_end = np.empty(len(values), np.int64), np.empty(len(values), np.int64)
        highest = np.empty(len(values))
        kernels.wall_runs(values, exterior, level, wall_start, wall_end, highest)
        return wall_start, wall_end, highest
    index = np.arange(values.shape[1])[None, :]
    with np.errstate(invalid="ignore"):
        wall_start = _first(values >= level)
        wall_end = _first(exterior & (index > wall_start[:, None]))
        in_run = (index >= wall_start[:, None]) & (index < wall_end[:, None]) & np.isfinite(values)
        highest = np.max(np.where(in_run, values, -np.inf), axis=1)
    return wall_start, wall_end, highest


def _in_run(values: np.ndarray, wall_start: np.ndarray, wall_end: np.ndarray) -> np.ndarray:
    index = np.arange(values.shape[1])[None, :]
    return (index >= wall_start[:, None]) & (index < wall_end[:, None]) & np.isfinite(values)


def _run_values_within(values: np.ndarray, wall_start, wall_end, low: float, high: float) -> np.ndarray:
    """The heights of the (K, T) values between each ray's wall_start and wall_end within [low, high]
    (row by row; a median of them does not depend on the order)."""
    kernels = compiled_kernels()
    if kernels is not None:
        out = np.empty(values.size)
        return out[:kernels.run_values_within(values, wall_start, wall_end, low, high, out)]
    with np.errstate(invalid="ignore"):
        return values[_in_run(values, wall_start, wall_end) & (values >= low) & (values <= high)]


def _rim_runs(values: np.ndarray, wall_start, wall_end, low: float, high: float):
    """Per ray, along its run from wall_start to before wall_end: (last_high: its last probe above `high`,
    -1 if none; at_rim (K, T): the probes beyond that within [low, high]; inner, outer: the first and the
    last of them, T and -1 if none)."""
    count = values.shape[1]
    kernels = compiled_kernels()
    if kernels is not None:
        last_high, inner, outer = (np.empty(len(values), np.int64) for _ in range(3))
        at_rim = np.zeros(values.shape, dtype=bool)
        kernels.rim_runs(values, wall_start, wall_end, low, high, last_high, at_rim, inner, outer)
        return last_high, at_rim, inner, outer
    index = np.arange(count)[None, :]
    in_run = _in_run(values, wall_start, wall_end)
    with np.errstate(invalid="ignore"):
        above = in_run & (values > high)
        last_high = np.where(above.any(axis=1), count - 1 - np.argmax(above[:, ::-1], axis=1), -1)
        at_rim = in_run & (values >= low) & (values <= high) & (index > last_high[:, None])
    return last_high, at_rim, _first(at_rim), count - 1 - _first(at_rim[:, ::-1])


#: Passes of _fill_holes_in_surfaces (each fills one more cell in from a hole's border).
HOLE_STEPS = 15


def _fill_holes_in_surfaces(top: np.ndarray, *, steps: int) -> np.ndarray:
    """top with cells without data that have at least 5 of their 8 neighbours measured given their mean,
    `steps` times: a dropout on a rim top fills in from all round, while a shadow along a wall (measured
    on one side only) stays empty, so the first rim cell past it still marks the edge."""
    kernels = compiled_kernels()
    if kernels is not None:
        padded = np.full((top.shape[0] + 2, top.shape[1] + 2), np.nan, np.float32)
        padded[1:-1, 1:-1] = top
        kernels.fill_holes_in_surfaces(padded, steps)
        return padded[1:-1, 1:-1].astype(np.float64)
    height = top.astype(np.float32)
    measured = np.isfinite(height)
    if measured.all() or steps < 1:
        return height.astype(np.float64)
    ring = np.ones((3, 3), np.float32)
    ring[1, 1] = 0
    count = cv2.filter2D(measured.astype(np.float32), -1, ring, borderType=cv2.BORDER_CONSTANT)
    total = cv2.filter2D(np.where(measured, height, 0).astype(np.float32), -1, ring, borderType=cv2.BORDER_CONSTANT)
    grow = ~measured & (count >= 5)
    height[grow] = total[grow] / count[grow]
    # Later passes: only cells next to the ones just filled can have gained a neighbour (after the first
    # pass few cells fill, on a large image mostly empty), so they gather their 8 neighbours on a
    # NaN-padded copy instead of filtering the whole image again.
    rows, cols = height.shape
    padded = np.full((rows + 2, cols + 2), np.nan, np.float32)
    padded[1:-1, 1:-1] = height
    flat = padded.ravel()
    inner = np.zeros(padded.shape, dtype=bool)
    inner[1:-1, 1:-1] = True
    inner = inner.ravel()
    width = cols + 2
    offsets = np.array([-width - 1, -width, -width + 1, -1, 1, width - 1, width, width + 1])
    filled = np.flatnonzero(np.pad(grow, 1).ravel())
    mark = np.zeros(len(flat), dtype=bool)
    for _ in range(steps - 1):
        if not len(filled):
            break
        # Marks, not np.unique: a pass over a boolean image costs less than hashing the neighbours.
        mark[:] = False
        mark[(filled[:, None] + offsets).ravel()] = True
        mark &= inner
        candidates = np.flatnonzero(mark)
        candidates = candidates[~np.isfinite(flat[candidates])]
        around = flat[candidates[:, None] + offsets]
        seen = np.isfinite(around)
        number = seen.sum(axis=1)
        take = number >= 5
        filled = candidates[take]
        flat[filled] = np.where(seen[take], around[take], 0).sum(axis=1, dtype=np.float32) / number[take]
    return padded[1:-1, 1:-1].astype(np.float64)


def _rounded_hull(mask: np.ndarray, grid: Grid, radius: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples (K, 2) metres, CCW, about `step` apart, and their outward unit normals of the convex hull
    of a cell mask grown by `radius` (its corners become arcs, so that every point outside has one
    nearest sample and normal)."""
    hull = _mask_outline(mask, grid)
    hull = hull if polygon_area(hull) > 0 else hull[::-1]
    # All sides at once (one hull has a few dozen; a loop over them cost more than the rays).
    direction = np.roll(hull, -1, axis=0) - hull
    length = np.linalg.norm(direction, axis=1)
    keep = length >= 1e-9
    start, end = hull[keep], np.roll(hull, -1, axis=0)[keep]
    direction, length = direction[keep] / length[keep, None], length[keep]
    normal = np.column_stack([direction[:, 1], -direction[:, 0]])   # CCW: outward is to the right
    # Each side's samples, then the arc round its end corner to the next kept side's normal.
    per_side = np.ceil(length / step).astype(np.int64)      # as np.arange(0, length, step)
    side = np.repeat(np.arange(len(start)), per_side)
    t = (np.arange(len(side)) - np.repeat(np.cumsum(per_side) - per_side, per_side)) * step
    angle_a = np.arctan2(normal[:, 1], normal[:, 0])
    next_normal = np.roll(normal, -1, axis=0)
    turn = (np.arctan2(next_normal[:, 1], next_normal[:, 0]) - angle_a) % (2 * np.pi)
    # At least one ray per 2 degrees: the rays fan out of the corner and meet the rim far apart.
    angle_step = min(step / max(radius, 1e-6), np.radians(2.0))
    per_arc = np.ceil(turn / angle_step).astype(np.int64)
    corner = np.repeat(np.arange(len(start)), per_arc)
    angles = angle_a[corner] + (np.arange(len(corner)) - np.repeat(np.cumsum(per_arc) - per_arc, per_arc)) * angle_step
    arc = np.column_stack([np.cos(angles), np.sin(angles)])
    side_samples = start[side] + t[:, None] * direction[side] + radius * normal[side]
    arc_samples = end[corner] + radius * arc
    # Interleave: side k's samples, then corner k's arc.
    order = np.argsort(np.concatenate([side * 2, corner * 2 + 1]), kind="stable")
    samples = np.concatenate([side_samples, arc_samples])[order]
    normals = np.concatenate([normal[side], arc])[order]
    return samples, normals


def _ray_to_hull(origins: np.ndarray, directions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Where each ray (origin, unit direction) leaves the convex hull of the points; origins already
    outside it stay."""
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return origins
    hull = hull if polygon_area(hull) > 0 else hull[::-1]
    edges = np.roll(hull, -1, axis=0) - hull
    outward = np.column_stack([edges[:, 1], -edges[:, 0]])               # CCW: outward is to the right
    offset = np.einsum("ij,ij->i", outward, hull)                        # outward . x <= offset inside
    rate = directions @ outward.T                                        # (K, E)
    slack = offset[None, :] - origins @ outward.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rate > 1e-12, slack / rate, np.inf)
    t = np.min(t, axis=1)
    inside = np.all(slack >= 0, axis=1) & np.isfinite(t)
    return np.where(inside[:, None], origins + directions * t[:, None], origins)


#: The interior's convex hull is rounded by this much (metres) before rays leave it along its normals, so
#: that rays fan out of its corners.
HULL_ROUNDING = 0.01
#: Rays along the interior's hull every this many cells (see _outline).
RAY_SPACING = 1.5
#: Rays start this many cells inside the interior's hull (see _outline).
RAY_INSET = 2.0
#: How far the rim edge lies before the first cell at rim height at a step, in cells (see _outline).
STEP_BIAS = 0.4
#: Running medians along the outline, metres of hull: a wide one as the reference against which edges
#: further than OUTLIER_DISTANCE from it are dropped (flying pixels, parts), then a narrow one.
WIDE_WINDOW, NARROW_WINDOW, OUTLIER_DISTANCE = 0.04, 0.015, 0.015
#: ... and the windows hold at least this many fine cells of outline: on a coarse scan (a cell of 8-10 mm)
#: a 15 mm window holds one ray's cell, and the outline would follow each ray's quantization and noise.
WIDE_CELLS, NARROW_CELLS = 8.0, 5.0


def _running_mean(position: np.ndarray, values: np.ndarray, half_width: float, period: float) -> np.ndarray:
    """The mean of the values within +-half_width of each sample along a closed curve (positions in
    arc length, `period` round)."""
    padded_at = np.concatenate([position - period, position, position + period])
    total = np.concatenate([[0.0], np.cumsum(np.tile(values, 3))])
    low = np.searchsorted(padded_at, position - half_width)
    high = np.searchsorted(padded_at, position + half_width, side="right")
    return (total[high] - total[low]) / np.maximum(high - low, 1)


#: Stretch of outline (metres) over which at least half the rays must see an edge for the outline to
#: follow them; elsewhere it is the convex hull of the outline seen.
SUPPORT_WINDOW = 0.06


def _polygon_from_offsets(curve: np.ndarray, normals: np.ndarray, offsets: np.ndarray, step: float) -> np.ndarray:
    """The outline at the rim edges: per hull sample its edge's offset along the normal (NaN: none seen),
    outliers dropped against a wide running median, a narrow one, gaps filled along the hull; where no
    edge was seen over a stretch, the convex hull of the outline seen (a corner hidden behind an arm, a
    broken rim piece). The windows are lengths along the outline, not the hull: at a hull corner many
    rays fan out of one point and reach the rim far apart."""
    valid = np.isfinite(offsets)

    def arc_length(offset):
        outline = curve + normals * offset[:, None]
        gaps = np.linalg.norm(np.diff(outline, axis=0, append=outline[:1]), axis=1)
        return np.concatenate([[0.0], np.cumsum(gaps)[:-1]]), float(gaps.sum())

    position, period = arc_length(np.zeros(len(curve)))
    fine_pixel = step / 0.75
    wide, narrow = max(WIDE_WINDOW, WIDE_CELLS * fine_pixel), max(NARROW_WINDOW, NARROW_CELLS * fine_pixel)
    reference = _running_median(position, np.where(valid, offsets, 0.0), valid, wide / 2, period)
    position, period = arc_length(reference)
    # Inward only: parts and flying pixels pull edges in; a corner of the rim stands out of the median.
    kept = valid & (offsets >= reference - OUTLIER_DISTANCE)
    if kept.sum() >= 10:
        valid = kept
    profile = _running_median(position, np.where(valid, offsets, 0.0), valid, narrow / 2, period)
    outline = curve + normals * profile[:, None]
    # Samples where fewer than half the rays within the support window saw an edge (a few flying pixels
    # in a gap must not hold the outline in).
    density = _running_mean(position, valid.astype(np.float64), SUPPORT_WINDOW / 2, period)
    unsupported = density < 0.5
    if unsupported.any() and (~unsupported).sum() >= 3:
        outline[unsupported] = _ray_to_hull(outline[unsupported], normals[unsupported], outline[~unsupported])
    simple = cv2.approxPolyDP(outline.astype(np.float32), step / 2, True).reshape(-1, 2).astype(np.float64)
    outline = simple if len(simple) >= 3 else outline
    return outline if polygon_area(outline) > 0 else outline[::-1]


#: A rounded rectangle replaces the outline when this share of the rim edges lies within the tolerance of it.
BOX_INLIER_SHARE = 0.85
#: ... and the edges were seen on this share of the rays (a bin whose rim is mostly hidden or out of view keeps
#: the outline of what is seen).
BOX_MIN_COVERAGE = 0.75


def _rounded_rectangle_distance(params: np.ndarray, xy: np.ndarray, *, jacobian: bool = False):
    """Signed distance (m, > 0 outside) of (N, 2) points from the rounded rectangle
    params = (centre x, centre y, half length, half width, angle rad, corner radius); with jacobian, also its
    (N, 6) derivatives by the params."""
    cx, cy, hx, hy, angle, radius = params
    cos, sin = np.cos(angle), np.sin(angle)
    dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
    u = np.column_stack([dx * cos + dy * sin, -dx * sin + dy * cos])
    q = np.abs(u) - np.array([hx - radius, hy - radius])
    corner = (q > 0).all(axis=1)
    out = np.maximum(q, 0.0)
    length = np.hypot(out[:, 0], out[:, 1])
    distance = length + np.minimum(q.max(axis=1), 0.0) - radius
    if not jacobian:
        return distance
    # d distance / d q: the unit vector to the arc's centre off the corners, the axis of the larger q elsewhere.
    along = np.zeros_like(q)
    along[corner] = q[corner] / np.maximum(length[corner], 1e-12)[:, None]
    larger = np.argmax(q, axis=1)
    along[~corner, larger[~corner]] = 1.0
    g = along * np.sign(u)                                   # d distance / d u
    d_centre = -np.column_stack([g[:, 0] * cos - g[:, 1] * sin, g[:, 0] * sin + g[:, 1] * cos])
    d_angle = g[:, 0] * u[:, 1] - g[:, 1] * u[:, 0]
    return distance, np.column_stack([d_centre, -along[:, 0], -along[:, 1], d_angle, along.sum(axis=1) - 1.0])


def _rounded_rectangle_polygon(params: np.ndarray, step: float) -> np.ndarray:
    """(V, 2) CCW outline of the rounded rectangle params, a vertex at least every step along its arcs."""
    cx, cy, hx, hy, angle, radius = params
    radius = float(np.clip(radius, 0.0, min(hx, hy)))
    per_arc = max(2, int(np.ceil(0.5 * np.pi * radius / max(step, 1e-4))) + 1)
    corners = []
    for index, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        start = 0.5 * np.pi * index
        turn = np.linspace(start, start + 0.5 * np.pi, per_arc)
        corners.append(np.column_stack([sx * (hx - radius) + radius * np.cos(turn),
                                        sy * (hy - radius) + radius * np.sin(turn)]))
    local = np.concatenate(corners)
    cos, sin = np.cos(angle), np.sin(angle)
    return np.column_stack([cx + local[:, 0] * cos - local[:, 1] * sin, cy + local[:, 0] * sin + local[:, 1] * cos])


def _boxy_outline(edges_xy: np.ndarray, polygon: np.ndarray, *, tolerance: float, step: float) -> np.ndarray | None:
    """The rounded rectangle that the rim edges (N, 2) follow, or None when they do not (a soft tote's bulge, a
    round or odd bin): most bins are rounded rectangles, and a fit of six numbers to all the edges places each
    side and corner from hundreds of rays, where the running medians of _polygon_from_offsets follow each
    stretch's noise and round square corners off. The fit starts from the outline's minimum-area rectangle,
    its corner radius from the area that rectangle has in excess, and is robust (parts against a wall, a
    broken rim piece pull single edges in)."""
    if len(edges_xy) < 20 or len(polygon) < 3:
        return None
    (cx, cy), (length, width), angle_deg = cv2.minAreaRect(polygon.astype(np.float32))
    excess = max(length * width - polygon_area(polygon), 0.0)
    radius = min(np.sqrt(excess / (4 - np.pi)), 0.5 * min(length, width))
    params = _fit_rounded_rectangle(np.array([cx, cy, length / 2, width / 2, np.radians(angle_deg), radius]),
                                    edges_xy, scale=tolerance / 2)
    if not np.isfinite(params).all():
        return None
    # The share alone decides: on exact rounded rectangles (benchmarks/localization.py's procedural scenes) the edges
    # lie outside the fit by 0.5-1.5 tolerances over stretches of 8 cm, as much as an oval tub's would, so no
    # test of the residuals' runs tells the two apart. An oval it accepts lies within about 1 cm of its fit.
    residual = _rounded_rectangle_distance(params, edges_xy)
    if np.mean(np.abs(residual) <= tolerance) < BOX_INLIER_SHARE:
        return None
    return _rounded_rectangle_polygon(params, step)


def _fit_rounded_rectangle(params: np.ndarray, xy: np.ndarray, *, scale: float, iterations: int = 20,
                           converged: float = 1e-4) -> np.ndarray:
    """Robust (soft-L1, scale metres) least-squares rounded rectangle through (N, 2) points from params:
    Levenberg-Marquardt on iteratively reweighted residuals. Hand-written because six parameters need no general
    solver: scipy's least_squares with the same loss took 17 ms median (140 ms at worst) per bin here. Stops when
    no parameter moves by more than `converged` (metres; radians for the angle: 0.1 mm a metre off the centre)."""
    def clamp(p):  # on Python floats: numpy's scalar clip costs more than the rest of an iteration's bookkeeping
        cx, cy, hx, hy, angle, radius = (float(v) for v in p)
        hx, hy = max(hx, 0.01), max(hy, 0.01)
        return np.array([cx, cy, hx, hy, angle, min(max(radius, 0.0), hx, hy)])

    def cost(r):
        return float(np.sum(2.0 * (np.sqrt(1.0 + (r / scale) ** 2) - 1.0)))

    params = clamp(np.asarray(params, dtype=np.float64))
    residual = _rounded_rectangle_distance(params, xy)
    current, damping = cost(residual), 1e-3
    for _ in range(iterations):
        weight = 1.0 / np.sqrt(1.0 + (residual / scale) ** 2)
        _, jacobian = _rounded_rectangle_distance(params, xy, jacobian=True)
        normal = jacobian.T @ (jacobian * weight[:, None])
        gradient = jacobian.T @ (weight * residual)
        while True:
            try:
                delta = -np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), gradient)
            except np.linalg.LinAlgError:
                return params
            candidate = clamp(params + delta)
            candidate_residual = _rounded_rectangle_distance(candidate, xy)
            if cost(candidate_residual) <= current:
                params, residual, current = candidate, candidate_residual, cost(candidate_residual)
                damping = max(damping / 3.0, 1e-9)
                break
            damping *= 4.0
            if damping > 1e6:
                return params
        if np.abs(delta).max() < converged:
            break
    return params


# --- detection ------------------------------------------------------------------------------------------

#: A first detection less sure than this (or none) is tried again with wide unseen patches filled at their
#: border's highest height (_fill_missing's "highest"), and the second taken when it is surer and at least this sure.
SECOND_TRY_CONFIDENCE = 0.5


def detect_bin(points: np.ndarray, *, min_pixel_size: float = 0.004, plane_tolerance: float = 0.005,
               min_wall_height: float = 0.025, min_area: float = 0.01, rim_margin: float = 0.006,
               roi_margin: float = 0.02, max_points: int = MAX_DETECTION_POINTS, seed: int = 0) -> BinDetection:
    """Find the bin (or the flat work surface) in a scan.

    points : (N, 3) or (H, W, 3) float ndarray — metres, world frame, z up; NaN rows allowed. An organized
        (H, W, 3) cloud also tells where the camera looks (its image centre), which picks the bin among
        several in view.
    min_pixel_size : height-image cell, metres (larger for sparse or wide views).
    plane_tolerance : RANSAC inlier distance and floor band, metres (wider for noisy sensors).
    min_wall_height : a floor is a bin floor when walls at least this high enclose it, metres.
    min_area : smallest interior, m^2.
    rim_margin : the outline is where the wall reaches this far (or 3 sigma of the noise) below the rim,
        metres; on a wall with draft a, it lies rim_margin * tan(a) inside the rim.
    roi_margin : added around the interior outline for the roi, metres.
    seed : RANSAC's random seed (the result is deterministic for a given seed).

    Examples
    --------
    >>> from binseg.localization.scenes import ToteScene, make_tote_scene
    >>> detection = detect_bin(make_tote_scene(ToteScene(num_parts=0, spacing=0.006)))
    >>> detection.kind, round(detection.rim_z, 2)
    ('bin', 0.2)
    """
    start = time.perf_counter()
    points = _check_points(points)
    sample = _subsample(points, max_points)
    if len(sample) < 100:
        raise InputError(f"points must hold at least 100 finite points to find a bin, got {len(sample)}")
    x_min, x_max, y_min, y_max = robust_extent(sample, max_points=20_000)
    low, high = np.array([x_min, y_min]), np.array([x_max, y_max])
    pixel = max(min_pixel_size, _pixel_for(sample[:, :2], low, high, POINTS_PER_CELL),
                float(np.max(high - low)) / MAX_CELLS_PER_SIDE)
    image = _height_image(sample, _grid_over(low, high, pixel))
    grid = image.grid
    pixel = grid.pixel_size
    noise = _cell_noise(image.mean)
    tolerance = max(plane_tolerance, 2.5 * noise)
    level = max(min_wall_height, 5.0 * noise)
    timings = {"height_image": (time.perf_counter() - start) * 1e3}

    is_flat = _flat_cells(image.mean, pixel, noise=max(plane_tolerance, 4.0 * noise))
    min_cells = max(30, int(min_area / pixel ** 2 / 10))
    centre = _view_centre(points, sample)
    outside = _unseen_outside(image.top, pixel, beyond_data=True)
    candidates = _candidates(image, is_flat, outside, centre, tolerance=tolerance, level=level,
                             min_area=min_area, min_cells=min_cells, seed=seed)
    timings["candidates"] = (time.perf_counter() - start) * 1e3 - sum(timings.values())
    num_planes = 0
    detection, second_try = None, False
    if candidates:
        best = _choose(candidates, grid)
        detection = _bin_detection(points, image, best, is_flat, tolerance=tolerance, level=level, noise=noise,
                                   rim_margin=rim_margin, roi_margin=roi_margin, min_cells=min_cells, seed=seed)
    if detection is None or detection.confidence < SECOND_TRY_CONFIDENCE:
        second = _candidates(image, is_flat, outside, centre, tolerance=tolerance, level=level, min_area=min_area,
                             min_cells=min_cells, seed=seed, unseen_fill="highest")
        if second:
            retry = _bin_detection(points, image, _choose(second, grid), is_flat, tolerance=tolerance, level=level,
                                   noise=noise, rim_margin=rim_margin, roi_margin=roi_margin, min_cells=min_cells,
                                   seed=seed)
            if retry.confidence >= SECOND_TRY_CONFIDENCE and (detection is None or retry.confidence > detection.confidence):
                detection, candidates, second_try = retry, second, True
    if detection is None:
        # No bin: the work surface is an upward plane (RANSAC among the flat cells; walls and part
        # edges would only slow it down and never give one).
        x, y = grid.cell_centres()
        rows, cols = np.nonzero(is_flat)
        flat_xyz = np.column_stack([x[cols], y[rows], image.mean[rows, cols]])
        planes = upward_planes(flat_xyz, threshold=tolerance, min_inliers=min_cells, seed=seed, max_planes=MAX_PLANES)
        num_planes = len(planes)
        if not planes:
            raise InputError("points hold no upward-facing surface (floor, table) to localize a bin on; "
                             "is the cloud z-up (see --frame/--extrinsics)?")
        detection = _flat_detection(image, planes, is_flat, centre, tolerance=tolerance, roi_margin=roi_margin)
    timings["outline"] = (time.perf_counter() - start) * 1e3 - sum(timings.values())
    diagnostics = {**detection.diagnostics, "num_points_used": int(len(sample)), "pixel_size": pixel,
                   "noise": round(noise, 5), "extent": [round(v, 4) for v in (x_min, x_max, y_min, y_max)],
                   "num_planes": num_planes, "num_bin_candidates": len(candidates), "second_try": second_try,
                   "view_centre": [round(float(v), 4) for v in centre],
                   "timings_ms": {k: round(v, 3) for k, v in timings.items()}}
    object.__setattr__(detection, "diagnostics", diagnostics)
    object.__setattr__(detection, "noise", float(noise))
    return detection


def locate_bin(points: np.ndarray) -> BinDetection | None:
    """The bin in a scan (detect_bin with its defaults), or None when no bin is in view (a flat work surface,
    or nothing bin-like at all): what `segment` localizes and what training computes the floor input from."""
    try:
        detection = detect_bin(points)
    except InputError:  # nothing bin-like in view (no upward surface)
        return None
    return detection if detection is not None and detection.is_bin else None


def _bin_detection(points: np.ndarray, image: _HeightImage, best: _Candidate, is_flat: np.ndarray, *,
                   tolerance: float, level: float, noise: float, rim_margin: float, roi_margin: float,
                   min_cells: int, seed: int) -> BinDetection:
    grid = image.grid
    region_points = _region_points(image, best.region)
    plane, floor_rms = _refit_floor(region_points, best.plane, tolerance)
    region = _with_enclosed_pockets(image, best.region, plane, level=level, noise=noise)
    outline = _outline(points, grid, region, plane, level=level, noise=noise, rim_margin=rim_margin,
                       touches_edge=best.touches_edge, sample_points=image.points)
    if outline is not None and outline.rim_coverage >= MIN_RIM_COVERAGE:
        plane = _level_with_rim(region_points, plane, outline.rim_points, tolerance=tolerance)
    # The level last, so that the outline, found with the floor as it was, does not move with it.
    patch_level = _patch_floor_level(region_points, plane, tolerance)
    if patch_level is not None:
        plane = np.append(plane[:3], plane[3] - patch_level)
    above_top = _above(image, plane, image.top)
    if outline is not None:
        inner, rim_height, coverage = outline.polygon, outline.rim_height, outline.rim_coverage
    else:
        inner = _mask_outline(best.region, grid)
        ring = _dilate(best.region, 2) & ~best.region
        values = above_top[ring & np.isfinite(above_top)]
        rim_height = float(np.median(values)) if len(values) else level
        coverage = float(np.isfinite(above_top[ring]).mean()) if ring.any() else 0.0
    with np.errstate(invalid="ignore"):
        floor_cells = best.region & (np.abs(_above(image, plane, image.mean)) < tolerance)
    opened = cv2.morphologyEx(floor_cells.view(np.uint8), cv2.MORPH_OPEN, _SQUARE).astype(bool)
    floor_cells = opened if opened.sum() >= 3 else floor_cells
    floor_polygon = _mask_outline(floor_cells, grid) if floor_cells.sum() >= 3 else inner
    centroid = inner.mean(axis=0, keepdims=True)
    floor_z = float(plane_z(plane, centroid)[0])
    confidence = float(np.clip((rim_height - 0.01) / 0.04, 0.0, 1.0) * coverage * best.wall_share)
    support = _support_plane(image, plane, best.region, is_flat, tolerance=tolerance, min_cells=min_cells, seed=seed)
    diagnostics = {"wall_height": round(rim_height, 4), "floor_rms": round(floor_rms, 5),
                   "floor_tilt_deg": round(plane_tilt_deg(plane), 3), "rim_coverage": round(coverage, 3),
                   "wall_share": round(best.wall_share, 3), "touches_view_edge": best.touches_edge,
                   "interior_area_m2": round(abs(polygon_area(inner)), 5), "floor_cells": best.floor_cells,
                   "wall_level": round(level, 4),
                   "outline_pixel": round(outline.pixel, 5) if outline is not None else None,
                   "view_centre_distance": round(best.centre_distance, 4)}
    return BinDetection(kind="bin", floor_plane=plane, support_plane=support, inner_polygon_xy=inner,
                        floor_polygon_xy=floor_polygon, rim_z=floor_z + rim_height, floor_z=floor_z,
                        roi=_roi(inner, roi_margin), confidence=confidence, diagnostics=diagnostics)


def _flat_detection(image: _HeightImage, planes, is_flat: np.ndarray, centre: np.ndarray, *, tolerance: float,
                    roi_margin: float) -> BinDetection:
    """No enclosure: the work surface is the upward surface under the view centre (the parts lie on it),
    else the largest; its outline is the hull of its patch (parts on it are inside the hull)."""
    grid = image.grid
    x, y = grid.cell_centres()
    best = None
    for plane, _ in planes:
        with np.errstate(invalid="ignore"):
            inlier = is_flat & (np.abs(_above(image, plane, image.mean)) < tolerance)
        closed = _close(inlier)
        num, labels = cv2.connectedComponents(closed.view(np.uint8), connectivity=8)
        if num <= 1:
            continue
        sizes = np.bincount(labels.ravel(), minlength=num)
        sizes[0] = 0
        label = int(np.argmax(sizes))
        patch = labels == label
        rows, cols = np.nonzero(patch)
        distance = float(np.sqrt(np.min((x[cols] - centre[0]) ** 2 + (y[rows] - centre[1]) ** 2)))
        key = (distance > 0.1, -int(sizes[label]))
        if best is None or key < best[0]:
            best = (key, plane, patch, int(sizes[label]))
    _, plane, patch, size = best
    plane, floor_rms = _refit_floor(_region_points(image, patch & np.isfinite(image.top)), plane, tolerance)
    outline = _mask_outline(patch, grid)
    surface_z = float(plane_z(plane, outline.mean(axis=0, keepdims=True))[0])
    diagnostics = {"wall_height": 0.0, "floor_rms": round(floor_rms, 5), "floor_tilt_deg": round(plane_tilt_deg(plane), 3),
                   "interior_area_m2": round(abs(polygon_area(outline)), 5)}
    return BinDetection(kind="flat_surface", floor_plane=plane, support_plane=plane, inner_polygon_xy=outline,
                        floor_polygon_xy=outline, rim_z=surface_z, floor_z=surface_z, roi=_roi(outline, roi_margin),
                        confidence=float(np.clip(size * grid.pixel_size ** 2 / 0.05, 0.0, 1.0)),
                        diagnostics=diagnostics)


def warm_up() -> bool:
    """Compile (or load from numba's disk cache) the detection kernels now, for float32 and float64 clouds,
    so that the first scan does not pay for it; True when the compiled kernels are in use."""
    if compiled_kernels() is None:
        return False
    from binseg.localization.scenes import ToteScene, make_tote_scene

    points = make_tote_scene(ToteScene(num_parts=2, spacing=0.01))
    for dtype in (np.float32, np.float64):
        detect_bin(points.astype(dtype))
    return True
