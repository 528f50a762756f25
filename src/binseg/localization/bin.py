"""Bin localization on the scan itself: (N, 3) points (metres, world z up) -> BinDetection (the bin's
interior outline at rim level, its floor plane and outline, the support plane, an roi), or a flat work
surface when the scan holds no bin.

Method, on a subsample and a coarse height image (highest z per cell, 4 mm or coarser):
1. upward planes by RANSAC among the flat cells: floor, table, rim tops, part tops;
2. for each plane, its largest patches of inlier cells are candidate floors. The spill height of a patch
   is the lowest level at which a flood from it, over cells lower than that level, reaches the edge of
   the view: the rim height. Cells without data block the flood (a hole in a rim never opens a bin),
   except those connected to the edge of the view (beyond the field of view, the shadow of a table edge).
   A patch whose spill height is a wall (>= min_wall_height) bounds a bin interior: the cells it floods
   just below the spill height, holes filled;
3. the candidate holding the most floor wins; its floor plane is refit on the interior floor points,
   and its outline is the convex hull of the interior cells (parts leaning on a wall only notch it).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage

from binseg._checks import InputError
from binseg.localization.extent import robust_extent
from binseg.localization.plane import fit_plane, plane_height, plane_tilt_deg, plane_z, upward_planes
from binseg.types import Grid, finite_rows

KINDS = ("bin", "flat_surface")
#: Points used for detection; more only cost time (a 4 mm cell then holds several points).
MAX_DETECTION_POINTS = 60_000
#: Subsample points per height-image cell, on average over the view.
POINTS_PER_CELL = 2.0
#: Most height-image cells per side; the pixel grows for large views.
MAX_CELLS_PER_SIDE = 256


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
    diagnostics: dict = field(default_factory=dict)

    def interior_mask(self, points: np.ndarray, *, tolerance: float = 0.005) -> np.ndarray:
        """(...) bool per point of a (..., 3) array: inside the interior outline and no lower than
        tolerance (metres) below the floor plane. NaN rows are False."""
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
            "diagnostics": json.loads(json.dumps(self.diagnostics, default=float)),
        }

    @classmethod
    def from_json(cls, record: dict, *, source: str = "detection") -> "BinDetection":
        from binseg.localization.cell import check_geometry_record

        fields = check_geometry_record(record, source=source)
        return cls(**fields, confidence=float(record.get("confidence", 0.0)),
                   diagnostics=dict(record.get("diagnostics", {})))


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
    valid = finite_rows(flat)
    mask = np.zeros(len(flat), dtype=bool)
    xy = flat[valid, :2].astype(np.float64)
    col = np.floor((xy[:, 0] - low[0]) / POLYGON_RASTER + 0.5).astype(np.int64)
    row = np.floor((xy[:, 1] - low[1]) / POLYGON_RASTER + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < size[0]) & (row >= 0) & (row < size[1])
    inside[inside] = raster[row[inside], col[inside]] > 0
    inside[inside] = plane_height(floor_plane, flat[valid][inside]) > -tolerance
    mask[np.flatnonzero(valid)] = inside
    return mask.reshape(shape)


# --- the height image -----------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _HeightImage:
    grid: Grid
    height: np.ndarray          # (rows, cols) float64 highest z, NaN = no point
    points: np.ndarray          # (M, 3) float64 subsample used
    point_cell: np.ndarray      # (M,) flat cell of each subsample point (-1 outside)

    def centres(self) -> np.ndarray:
        x, y = self.grid.cell_centres()
        return np.stack(np.meshgrid(x, y), axis=-1)  # (rows, cols, 2)


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    flat = points.reshape(-1, 3)
    step = max(1, len(flat) // max_points)
    sample = flat[::step]
    return sample[finite_rows(sample)].astype(np.float64)


def _height_image(sample: np.ndarray, extent, *, min_pixel_size: float) -> _HeightImage:
    x_min, x_max, y_min, y_max = extent
    # About POINTS_PER_CELL points per cell (over the whole extent, so more where the scene is): sparser
    # cells leave the image too full of holes to tell a floor from a wall.
    spacing = np.sqrt((x_max - x_min) * (y_max - y_min) / max(len(sample), 1))
    pixel = max(min_pixel_size, spacing * np.sqrt(POINTS_PER_CELL),
                max(x_max - x_min, y_max - y_min) / MAX_CELLS_PER_SIDE)
    shape = (int(np.ceil((y_max - y_min) / pixel)) + 1, int(np.ceil((x_max - x_min) / pixel)) + 1)
    grid = Grid(origin_xy=(x_min + pixel / 2, y_min + pixel / 2), pixel_size=pixel, shape=shape)
    cell = grid.cells_of(sample)
    inside = cell >= 0
    # The highest point per cell: a cell that straddles a wall's edge then counts as wall, so that an
    # interior of cells below the rim ends inside the true outline by half a cell on average, not outside.
    height = np.full(grid.num_cells, -np.inf)
    np.maximum.at(height, cell[inside], sample[inside, 2])
    height = np.where(np.isfinite(height), height, np.nan).reshape(shape)
    return _HeightImage(grid=grid, height=_drop_spikes(height), points=sample, point_cell=cell)


def _drop_spikes(height: np.ndarray, *, jump: float = 0.02) -> np.ndarray:
    """Cells more than `jump` (metres) above all eight neighbours, or with no measured neighbour, become
    empty: one stray point per cell (a flying pixel, a reflection) would otherwise stand as a post."""
    ring = np.ones((3, 3), np.uint8)
    ring[1, 1] = 0
    neighbours = cv2.dilate(np.where(np.isfinite(height), height, -np.inf).astype(np.float32), ring)
    with np.errstate(invalid="ignore"):
        spike = np.isfinite(height) & ~(height <= neighbours + jump)
    return np.where(spike, np.nan, height)



def _flat_cells(height: np.ndarray, pixel: float, *, noise: float, max_slope_deg: float = 30.0) -> np.ndarray:
    """(rows, cols) bool: measured cells whose measured 3x3 neighbours span less height than a
    max_slope_deg slope plus the noise allowance (empty neighbours are ignored, so holes keep floors flat)."""
    finite = np.isfinite(height)
    kernel = np.ones((3, 3), np.uint8)
    highest = cv2.dilate(np.where(finite, height, -np.inf).astype(np.float32), kernel)
    lowest = cv2.erode(np.where(finite, height, np.inf).astype(np.float32), kernel)
    with np.errstate(invalid="ignore", over="ignore"):
        return finite & (highest - lowest < 2 * pixel * np.tan(np.radians(max_slope_deg)) + noise)


def _plane_height_image(image: _HeightImage, plane: np.ndarray) -> np.ndarray:
    x, y = image.grid.cell_centres()
    # Broadcast the column and row coordinates: no (rows, cols, 2) array per plane.
    return (x[None, :] * plane[0] + y[:, None] * plane[1]) + image.height * plane[2] + plane[3]


# --- the spill search -----------------------------------------------------------------------------------

def _flood(passable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected labels of passable cells, and the labels that reach the image edge."""
    _, labels = cv2.connectedComponents(passable.view(np.uint8), connectivity=4)
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    return labels, np.unique(edge[edge > 0])


def _unseen_outside(height: np.ndarray, pixel: float, *, min_width: float = 0.03) -> np.ndarray:
    """(rows, cols) bool: wide regions without data that reach the image edge (beyond the field of view,
    the shadow of a table edge). They lead out of the view. Gaps narrower than min_width (metres) do
    not, nor do enclosed ones: a hole in a rim that meets the thin shadow band outside a wall must not
    open the bin."""
    missing = ~np.isfinite(height)
    radius = max(2, int(np.ceil(min_width / 2 / pixel)))
    core = ndimage.binary_erosion(missing, iterations=radius, border_value=1)
    labels, edge = _flood(core)
    return ndimage.binary_dilation(np.isin(labels, edge), iterations=radius) & missing


def _reaches_edge(above: np.ndarray, outside: np.ndarray, level: float, seed: np.ndarray) -> bool:
    with np.errstate(invalid="ignore"):
        passable = (above < level) | outside
    labels, edge = _flood(passable)
    return bool(np.isin(labels[seed], edge).any())


def _spill_level(above: np.ndarray, outside: np.ndarray, seed: np.ndarray, *, low: float, resolution: float) -> float:
    """Lowest level (metres above the plane) at which a flood from the seed cells reaches the image edge;
    `low` when it already does there. Binary search: reaching the edge only grows with the level."""
    if _reaches_edge(above, outside, low, seed):
        return low
    high = float(np.nanmax(above)) + resolution
    while high - low > resolution:
        middle = 0.5 * (low + high)
        if _reaches_edge(above, outside, middle, seed):
            high = middle
        else:
            low = middle
    return high


def _flooded_region(above: np.ndarray, level: float, seed: np.ndarray) -> np.ndarray:
    """Cells flooded from the seed below `level`, with the holes that parts and dropouts leave filled.
    Gaps in the data at its border stay out: a shadow inside a wall and a hole in the rim look alike, and
    adding both moved outlines by centimetres on the procedural scenes, while leaving both out costs only
    the (rare) shadow of a camera far off the bin's side."""
    with np.errstate(invalid="ignore"):
        passable = above < level
    labels, _ = _flood(passable)
    seed_labels = np.unique(labels[seed])
    region = np.isin(labels, seed_labels[seed_labels > 0])
    return ndimage.binary_fill_holes(region)


# --- outlines -------------------------------------------------------------------------------------------

def _mask_outline(mask: np.ndarray, grid: Grid) -> np.ndarray:
    """(V, 2) CCW convex outline (metres) of a cell mask: the hull of its cells' corners, so that it lies
    on the cells' outer edges as a region's true boundary does on average."""
    edge = mask & ~ndimage.binary_erosion(mask)
    rows, cols = np.nonzero(edge)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    cell_xy = np.column_stack([cols, rows]).astype(np.float64)
    xy = (cell_xy[:, None, :] + corners[None]).reshape(-1, 2)
    hull = cv2.convexHull(xy.astype(np.float32), clockwise=False).reshape(-1, 2).astype(np.float64)
    # Drop vertices that bend the hull by less than a quarter cell: rounded corners keep theirs.
    simple = cv2.approxPolyDP(hull.astype(np.float32), 0.25, True).reshape(-1, 2).astype(np.float64)
    if len(simple) >= 3:
        hull = simple
    polygon = np.asarray(grid.origin_xy) + hull * grid.pixel_size
    return polygon[::-1] if polygon_area(polygon) < 0 else polygon


#: Points per cell of the fine height image that places the outline; cells no smaller than this, metres.
FINE_POINTS_PER_CELL = 1.5
MIN_FINE_PIXEL = 0.002
#: Most points the fine image reads (the roi of the interior, evenly strided).
MAX_FINE_POINTS = 150_000


def _refine_interior(points: np.ndarray, coarse: Grid, interior: np.ndarray, plane: np.ndarray,
                     level: float) -> tuple[np.ndarray, Grid] | None:
    """The interior redone on a fine height image of the points near the coarse one, so that the outline
    is not limited by the coarse cell: the fine cells lower than `level` above the plane, within one
    coarse cell of the coarse interior and connected to its core, holes filled. None when the points are
    too sparse for a finer image."""
    pixel = coarse.pixel_size
    polygon = _mask_outline(interior, coarse)
    low, high = polygon.min(axis=0) - 2 * pixel, polygon.max(axis=0) + 2 * pixel
    flat = points.reshape(-1, 3)
    flat = flat[:: max(1, len(flat) // (4 * MAX_FINE_POINTS))]
    with np.errstate(invalid="ignore"):
        near = ((flat[:, 0] >= low[0]) & (flat[:, 0] <= high[0]) & (flat[:, 1] >= low[1]) & (flat[:, 1] <= high[1])
                & np.isfinite(flat[:, 2]))
    near_points = flat[near][:: max(1, int(near.sum()) // MAX_FINE_POINTS)].astype(np.float64)
    if len(near_points) < 100:
        return None
    fine_pixel = max(MIN_FINE_PIXEL, float(np.sqrt(np.prod(high - low) / len(near_points) * FINE_POINTS_PER_CELL)))
    if fine_pixel > 0.75 * pixel:
        return None
    shape = (int(np.ceil((high[1] - low[1]) / fine_pixel)) + 1, int(np.ceil((high[0] - low[0]) / fine_pixel)) + 1)
    grid = Grid(origin_xy=(low[0] + fine_pixel / 2, low[1] + fine_pixel / 2), pixel_size=fine_pixel, shape=shape)
    cell = grid.cells_of(near_points)
    height = np.full(grid.num_cells, -np.inf)
    np.maximum.at(height, cell[cell >= 0], near_points[cell >= 0, 2])
    height = _drop_spikes(np.where(np.isfinite(height), height, np.nan).reshape(shape))
    # Cells a sparse sampling left empty take their highest neighbour: a gap between two rim points
    # must not let the flood out.
    missing = ~np.isfinite(height)
    dilated = cv2.dilate(np.where(missing, -np.inf, height).astype(np.float32), np.ones((3, 3), np.uint8))
    height = np.where(missing & np.isfinite(dilated), dilated, height)
    x, y = grid.cell_centres()
    centres = np.stack(np.meshgrid(x, y), axis=-1)
    above = centres[..., 0] * plane[0] + centres[..., 1] * plane[1] + height * plane[2] + plane[3]
    coarse_cell = coarse.cells_of(centres.reshape(-1, 2)).reshape(shape)
    grown = ndimage.binary_dilation(interior).ravel()
    core = ndimage.binary_erosion(interior, iterations=2).ravel()
    if not core.any():
        core = interior.ravel()
    allowed = (coarse_cell >= 0) & grown[np.maximum(coarse_cell, 0)]
    seed = (coarse_cell >= 0) & core[np.maximum(coarse_cell, 0)]
    with np.errstate(invalid="ignore"):
        passable = allowed & (above < level)
    labels, _ = _flood(passable)
    seed_labels = np.unique(labels[seed & passable])
    region = np.isin(labels, seed_labels[seed_labels > 0])
    if not region.any():
        return None
    return ndimage.binary_fill_holes(region), grid


def _roi(polygon: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    low, high = polygon.min(axis=0) - margin, polygon.max(axis=0) + margin
    return float(low[0]), float(high[0]), float(low[1]), float(high[1])


# --- detection ------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Candidate:
    plane: np.ndarray
    plane_index: int
    seed: np.ndarray
    spill: float
    interior: np.ndarray
    floor_cells: int
    #: Bounded by the wall band and the view's edge (_band_enclosures), not by an enclosing flood.
    closed_border: bool = False


def _check_points(points) -> np.ndarray:
    points = np.asarray(points)
    if points.shape[-1] != 3 or points.ndim < 2:
        raise InputError(f"points must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(f"points must be numeric, got dtype {points.dtype}")
    return points


def detect_bin(points: np.ndarray, *, min_pixel_size: float = 0.004, plane_tolerance: float = 0.005,
               min_wall_height: float = 0.025, min_area: float = 0.01, rim_margin: float = 0.006,
               roi_margin: float = 0.02, max_points: int = MAX_DETECTION_POINTS, seed: int = 0) -> BinDetection:
    """Find the bin (or the flat work surface) in a scan.

    points : (N, 3) or (H, W, 3) float ndarray — metres, world frame, z up; NaN rows allowed.
    min_pixel_size : height-image cell, metres (larger for views wider than 256 cells).
    plane_tolerance : RANSAC inlier distance and floor band, metres.
    min_wall_height : a floor is a bin floor when walls at least this high enclose it, metres.
    min_area : smallest interior, m^2.
    rim_margin : the interior outline is taken this far (plus 4 sigma of the floor's noise) below the rim
        (spill) level, metres; on a wall with draft a, the outline lies rim_margin * tan(a) inside the rim.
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
    extent = robust_extent(sample)
    image = _height_image(sample, extent, min_pixel_size=min_pixel_size)
    grid, height = image.grid, image.height
    pixel = grid.pixel_size
    timings = {"height_image": (time.perf_counter() - start) * 1e3}

    # Flat cells only: walls and part edges would only slow RANSAC down and never give an upward plane.
    is_flat = _flat_cells(height, pixel, noise=plane_tolerance)
    centres = image.centres()
    flat_xyz = np.column_stack([centres[is_flat], height[is_flat]])
    min_cells = max(30, int(min_area / pixel ** 2 / 10))
    options = dict(plane_tolerance=plane_tolerance, min_wall_height=min_wall_height, min_area=min_area,
                   rim_margin=rim_margin, min_cells=min_cells)
    planes = upward_planes(flat_xyz, threshold=plane_tolerance, min_inliers=min_cells, seed=seed)
    timings["planes"] = (time.perf_counter() - start) * 1e3 - sum(timings.values())
    if not planes:
        raise InputError("points hold no upward-facing surface (floor, table) to localize a bin on; "
                         "is the cloud z-up (see --frame/--extrinsics)?")

    outside = _unseen_outside(height, pixel)
    candidates, num_evaluated = _enclosures(image, planes, is_flat, outside, **options)
    # A bin that fills the view leaves it through its walls, and its floor may reach the view's edge:
    # no flood is enclosed, or only a pocket of it. The wall band and the view's edge bound it instead.
    banded = _band_enclosures(image, planes, is_flat, outside, **options)
    best_open = max((c.floor_cells for c in candidates), default=0)
    candidates += [c for c in banded if c.floor_cells > 1.5 * best_open]
    timings["enclosures"] = (time.perf_counter() - start) * 1e3 - sum(timings.values())

    if candidates:
        best = max(candidates, key=lambda c: c.floor_cells)
        detection = _bin_detection(image, planes, best, outside, min_wall_height=min_wall_height,
                                   plane_tolerance=plane_tolerance, points=points,
                                   rim_margin=rim_margin, roi_margin=roi_margin)
    else:
        detection = _flat_detection(image, planes, is_flat, plane_tolerance=plane_tolerance, roi_margin=roi_margin)
    timings["outline"] = (time.perf_counter() - start) * 1e3 - sum(timings.values())
    diagnostics = {**detection.diagnostics, "num_points_used": int(len(sample)), "pixel_size": pixel,
                   "extent": [round(v, 4) for v in extent], "num_planes": len(planes),
                   "num_floor_candidates": num_evaluated, "num_bin_candidates": len(candidates),
                   "timings_ms": {k: round(v, 3) for k, v in timings.items()}}
    object.__setattr__(detection, "diagnostics", diagnostics)
    return detection


def _enclosures(image: _HeightImage, planes, is_flat: np.ndarray, outside: np.ndarray, *,
                plane_tolerance: float, min_wall_height: float, min_area: float, rim_margin: float,
                min_cells: int) -> tuple[list[_Candidate], int]:
    """Candidate bin interiors: for each upward plane, its two largest patches of inlier cells whose
    flood spills at least min_wall_height above it."""
    pixel = image.grid.pixel_size
    candidates, num_evaluated = [], 0
    for index, (plane, _) in enumerate(planes):
        above = _plane_height_image(image, plane)
        with np.errstate(invalid="ignore"):
            inlier = is_flat & (np.abs(above) < plane_tolerance)
        num, labels = cv2.connectedComponents(inlier.view(np.uint8), connectivity=4)
        if num <= 1:
            continue
        sizes = np.bincount(labels.ravel(), minlength=num)[1:]
        for label in 1 + np.argsort(sizes)[::-1][:2]:
            if sizes[label - 1] < min_cells:
                break
            seed_cells = labels == label
            num_evaluated += 1
            spill = _spill_level(above, outside, seed_cells, low=plane_tolerance, resolution=0.002)
            if spill < min_wall_height:
                continue
            interior = _flooded_region(above, spill - rim_margin, seed_cells)
            if interior.sum() * pixel ** 2 < min_area:
                continue
            floor_cells = int((inlier & interior).sum())
            candidates.append(_Candidate(plane, index, seed_cells, spill, interior, floor_cells))
    return candidates, num_evaluated


#: Least share of a banded interior's outer boundary that is wall band (the rest: the view's edge).
MIN_BAND_SHARE = 0.5
#: Most share of a banded interior's measured cells that may lie below its floor plane.
MAX_BELOW_SHARE = 0.05


def _band_enclosures(image: _HeightImage, planes, is_flat: np.ndarray, outside: np.ndarray, *,
                     plane_tolerance: float, min_wall_height: float, min_area: float, rim_margin: float,
                     min_cells: int) -> list[_Candidate]:
    """Interiors bounded by a wall band and the view's edge: for each upward plane, the band is the
    measured cells at least min_wall_height above it; the interior is the union of the band-free regions
    holding at least min_cells of the plane's inlier cells, holes (parts) filled, kept when the band
    makes at least MIN_BAND_SHARE of its outer boundary (a table reaches the view's edge all round;
    parts on it are holes, not boundary)."""
    pixel = image.grid.pixel_size
    measured = np.isfinite(image.height)
    found = []
    for index, (plane, _) in enumerate(planes):
        above = _plane_height_image(image, plane)
        with np.errstate(invalid="ignore"):
            band = measured & (above >= min_wall_height)
            inlier = is_flat & (np.abs(above) < plane_tolerance)
        free = measured & ~band
        labels, _ = _flood(free)
        counts = np.bincount(labels[inlier], minlength=labels.max() + 1)
        counts[0] = 0
        keep = np.flatnonzero(counts >= min_cells)
        if not len(keep):
            continue
        region = ndimage.binary_fill_holes(np.isin(labels, keep))
        if region.sum() * pixel ** 2 < min_area:
            continue
        # A floor is the lowest surface inside: a part's top (or a tilted plane across parts) has
        # measured cells below it.
        with np.errstate(invalid="ignore"):
            below = int((region & (above < -2 * plane_tolerance)).sum())
        if below > MAX_BELOW_SHARE * int((region & measured).sum()):
            continue
        # The ring around it is wall band or missing data; missing data beyond the view (`outside`) is an
        # open side, a shadow beside a wall or part is neither.
        ring = ndimage.binary_dilation(region, iterations=1, border_value=0) & ~region
        on_edge = int(region[0].sum() + region[-1].sum() + region[:, 0].sum() + region[:, -1].sum())
        band_ring = int((ring & band).sum())
        share = band_ring / max(band_ring + int((ring & outside).sum()) + on_edge, 1)
        if share < MIN_BAND_SHARE:
            continue
        wall = float(np.nanmedian(above[ring & band]))
        found.append(_Candidate(plane, index, region & inlier, wall, region, int((inlier & region).sum()), True))
    return found


def _refit_floor(image: _HeightImage, plane: np.ndarray, interior: np.ndarray, tolerance: float) -> tuple[np.ndarray, float]:
    cell = image.point_cell
    in_interior = np.zeros(len(cell), dtype=bool)
    inside = cell >= 0
    in_interior[inside] = interior.ravel()[cell[inside]]
    for band in (2 * tolerance, tolerance):
        near = in_interior & (np.abs(plane_height(plane, image.points)) < band)
        if near.sum() < 3:
            break
        plane = fit_plane(image.points[near])
    residual = plane_height(plane, image.points[near]) if near.sum() else np.zeros(1)
    return plane, float(np.sqrt(np.mean(residual ** 2)))


def _support_plane(planes, floor_index: int, floor_plane: np.ndarray, interior: np.ndarray,
                   image: _HeightImage, is_flat: np.ndarray | None = None) -> np.ndarray | None:
    """The largest other upward plane below the floor whose inliers lie mostly outside the interior."""
    centre = image.grid.origin_xy
    best, best_count = None, 0
    for index, (plane, _) in enumerate(planes):
        if index == floor_index:
            continue
        above = _plane_height_image(image, plane)
        with np.errstate(invalid="ignore"):
            inlier = np.abs(above) < 0.005
        outside = int((inlier & ~interior).sum())
        is_below = plane_z(plane, np.array([centre]))[0] < plane_z(floor_plane, np.array([centre]))[0]
        if is_below and outside > best_count:
            best, best_count = plane, outside
    return best


def _bin_detection(image: _HeightImage, planes, best: _Candidate, outside: np.ndarray, *, min_wall_height: float,
                   plane_tolerance: float, points: np.ndarray | None = None,
                   rim_margin: float, roi_margin: float) -> BinDetection:
    grid = image.grid
    plane, floor_rms = _refit_floor(image, best.plane, best.interior, plane_tolerance)
    above = _plane_height_image(image, plane)
    # The flood leaves over the lowest path across the rim, which noise lifts by a few sigma: take the
    # outline far enough below the spill level that noisy rim cells stay out.
    margin = rim_margin + 4.0 * floor_rms
    if best.closed_border:
        spill = best.spill
    else:
        spill = _spill_level(above, outside, best.seed, low=plane_tolerance, resolution=0.001)
        interior = _flooded_region(above, spill - margin, best.seed)
        best = replace(best, spill=spill, interior=interior)
    level = min_wall_height if best.closed_border else spill - margin
    refined = _refine_interior(points, grid, best.interior, plane, level) if points is not None else None
    inner = _mask_outline(*refined) if refined is not None else _mask_outline(best.interior, grid)
    with np.errstate(invalid="ignore"):
        floor_cells = best.interior & (np.abs(above) < plane_tolerance)
    floor_cells = ndimage.binary_opening(floor_cells) if ndimage.binary_opening(floor_cells).sum() >= 3 else floor_cells
    floor_polygon = _mask_outline(floor_cells, grid) if floor_cells.sum() >= 3 else inner
    ring = ndimage.binary_dilation(best.interior, iterations=2) & ~best.interior
    ring_heights = image.height[ring]
    has_data = np.isfinite(ring_heights)
    centroid = inner.mean(axis=0, keepdims=True)
    floor_z = float(plane_z(plane, centroid)[0])
    rim_z = float(np.median(ring_heights[has_data])) if has_data.any() else floor_z + best.spill
    # The share of the outline bordered by measured rim, not by the edge of the view or missing data.
    open_edge = ring & ~np.isfinite(image.height)
    touches_view_edge = bool(best.interior[0].any() or best.interior[-1].any() or best.interior[:, 0].any()
                             or best.interior[:, -1].any())
    rim_coverage = float(has_data.mean()) if ring.any() else 0.0
    confidence = float(np.clip((best.spill - 0.01) / 0.04, 0.0, 1.0) * rim_coverage)
    support = _support_plane(planes, best.plane_index, plane, best.interior, image)
    diagnostics = {"wall_height": round(best.spill, 4), "floor_rms": round(floor_rms, 5),
                   "floor_tilt_deg": round(plane_tilt_deg(plane), 3), "rim_coverage": round(rim_coverage, 3),
                   "open_edge_cells": int(open_edge.sum()), "touches_view_edge": touches_view_edge,
                   "interior_area_m2": round(abs(polygon_area(inner)), 5),
                   "floor_cells": best.floor_cells, "plane_candidate": best.plane_index,
                   "outline_level": round(spill - margin, 4), "closed_border": best.closed_border}
    return BinDetection(kind="bin", floor_plane=plane, support_plane=support, inner_polygon_xy=inner,
                        floor_polygon_xy=floor_polygon, rim_z=rim_z, floor_z=floor_z,
                        roi=_roi(inner, roi_margin), confidence=confidence, diagnostics=diagnostics)


def _flat_detection(image: _HeightImage, planes, is_flat: np.ndarray, *, plane_tolerance: float,
                    roi_margin: float) -> BinDetection:
    """No enclosure: the largest upward surface is the work surface; its outline is the hull of its
    largest patch (parts on it are inside the hull)."""
    grid = image.grid
    best_plane, best_patch, best_size = None, None, 0
    for plane, _ in planes:
        above = _plane_height_image(image, plane)
        with np.errstate(invalid="ignore"):
            inlier = is_flat & (np.abs(above) < plane_tolerance)
        closed = ndimage.binary_closing(inlier, iterations=2) | inlier
        num, labels = cv2.connectedComponents(closed.view(np.uint8), connectivity=8)
        if num <= 1:
            continue
        sizes = np.bincount(labels.ravel(), minlength=num)[1:]
        if sizes.max() > best_size:
            best_plane, best_patch, best_size = plane, labels == 1 + int(np.argmax(sizes)), int(sizes.max())
    patch = best_patch & np.isfinite(image.height)
    plane, floor_rms = _refit_floor(image, best_plane, patch, plane_tolerance)
    outline = _mask_outline(best_patch, grid)
    surface_z = float(plane_z(plane, outline.mean(axis=0, keepdims=True))[0])
    diagnostics = {"wall_height": 0.0, "floor_rms": round(floor_rms, 5), "floor_tilt_deg": round(plane_tilt_deg(plane), 3),
                   "interior_area_m2": round(abs(polygon_area(outline)), 5)}
    return BinDetection(kind="flat_surface", floor_plane=plane, support_plane=plane, inner_polygon_xy=outline,
                        floor_polygon_xy=outline, rim_z=surface_z, floor_z=surface_z, roi=_roi(outline, roi_margin),
                        confidence=float(np.clip(best_size * grid.pixel_size ** 2 / 0.05, 0.0, 1.0)),
                        diagnostics=diagnostics)
