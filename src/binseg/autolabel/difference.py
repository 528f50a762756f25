"""Section III-B of the paper: labels from the difference between a filled scan and the empty bin.

(M, 3) empty-bin points, merged from several scans -> EmptyReference; (N, 3) filled points -> (N,) uint8
labels by equation 2: a point is BACKGROUND when an empty-bin point of its XY grid cell lies within d_max
of it, else WORKPIECE. Clouds are z-up, metres, one world frame shared by the empty and filled scans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from binseg._checks import InputError
from binseg.types import BACKGROUND, IGNORE, WORKPIECE, Grid

#: Extra cells around the reference's XY bounding box, so that a filled point just outside the
#: reference still gets a cell (and, with check_neighbours, can meet the reference next to it).
_GRID_MARGIN_CELLS = 2
#: Largest accepted cell size and d_max, metres: beyond this the rule no longer describes a bin.
MAX_CELL_SIZE = 0.1
MAX_D_MAX = 0.1
#: Cells are separated by this much in the search space (see EmptyReference); must exceed
#: d_max + 2 * cell_size, which the two limits above guarantee.
_CELL_SEPARATION = 1.0


@dataclass(frozen=True, eq=False)
class EmptyReference:
    """The merged empty-bin scans, indexed for equation 2.

    points : (M, 3) float32 — metres, world frame, z up; finite points only.
    grid : the XY grid of cell size s_gc (metres) over the reference (plus a margin of 2 cells).
    has_points : (rows, cols) bool — cells that hold at least one reference point.
    num_scans : how many empty scans were merged.
    smoothing : cell size of smooth_heights applied to the merged reference before equation 2, metres;
        0 = the paper's rule on the raw points.

    The search space moves each point by (col, row) * _CELL_SEPARATION in x and y, so two points of
    different cells are always farther apart than any accepted d_max while two points of one cell keep
    their true 3-D offset: a single nearest-neighbour query with an upper bound of d_max then answers
    "is there an empty point of this cell within d_max?" for all filled points at once.
    """

    points: np.ndarray
    grid: Grid
    has_points: np.ndarray
    num_scans: int
    smoothing: float
    _tree: object
    _searched: np.ndarray | None = None
    _cache: dict = field(default_factory=dict)

    def _plain_tree(self):
        """A KD-tree of the (smoothed) reference points as they are, built on first use."""
        if "plain" not in self._cache:
            from scipy.spatial import cKDTree

            self._cache["plain"] = cKDTree(self._searched, leafsize=32, balanced_tree=False, compact_nodes=False)
        return self._cache["plain"]

    @property
    def cell_size(self) -> float:
        return self.grid.pixel_size

    @property
    def num_points(self) -> int:
        return len(self.points)



def _row_col(grid: Grid, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat cell (-1 off the grid), row and col of each point, through Grid.cells_of."""
    flat = grid.cells_of(points)
    cols = grid.shape[1]
    return flat, flat // cols, flat % cols


def _search_points(points: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """(N, 3) float64 points moved into the search space of EmptyReference."""
    shifted = points.astype(np.float64)
    shifted[:, 0] += col * _CELL_SEPARATION
    shifted[:, 1] += row * _CELL_SEPARATION
    return shifted


def _check_points(points, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {points.dtype}")
    return points


def _check_length(value: float, name: str, limit: float) -> float:
    if isinstance(value, bool) or not np.isfinite(value) or not 0 < value <= limit:
        raise InputError(f"{name} must be a positive length of at most {limit * 1000:g} mm (given in metres), "
                         f"got {value!r}")
    return float(value)


def merge_clouds(clouds: list[np.ndarray]) -> np.ndarray:
    """Concatenate the finite points of several (N_i, 3) clouds into one (M, 3) float32 array, metres.

    >>> merge_clouds([np.zeros((2, 3)), np.array([[1.0, 2.0, np.nan]])]).shape
    (2, 3)
    """
    if len(clouds) == 0:
        raise InputError("empty-bin scans must be at least one, got none; record the empty bin and pass --empty")
    parts = []
    for index, cloud in enumerate(clouds):
        points = _check_points(cloud, f"empty scan {index}")
        parts.append(points[np.isfinite(points).all(axis=1)].astype(np.float32))
    merged = np.concatenate(parts, axis=0)
    if len(merged) == 0:
        raise InputError("empty-bin scans must hold finite points, got none")
    return merged


def build_reference(empty_clouds: list[np.ndarray], *, cell_size: float, smoothing: float = 0.0) -> EmptyReference:
    """Merge the empty-bin scans and index them by XY cell of size cell_size.

    empty_clouds : list of (N_i, 3) float ndarrays — metres, world frame, z up; NaN rows are dropped.
    cell_size : s_gc, metres.
    smoothing : 0, or the cell size (metres) of smooth_heights applied to the merged reference. With a
        noisy sensor, equation 2 on raw points takes the minimum distance over many noisy empty-bin points
        and so calls a thin part background; a denoised reference surface keeps only the filled scan's
        own noise (the filled scan itself stays raw, so part edges stay sharp).

    >>> ref = build_reference([np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])], cell_size=0.002)
    >>> ref.num_points, ref.grid.shape, int(ref.has_points.sum())
    (2, (5, 10), 2)
    """
    from scipy.spatial import cKDTree

    cell_size = _check_length(cell_size, "cell size s_gc", MAX_CELL_SIZE)
    smoothing = 0.0 if smoothing == 0 else _check_length(smoothing, "smoothing cell size", MAX_CELL_SIZE)
    points = merge_clouds(list(empty_clouds))
    searched = smooth_heights(points, cell_size=smoothing) if smoothing else points
    low, high = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    margin = _GRID_MARGIN_CELLS * cell_size
    cells = np.floor((high - low) / cell_size + 0.5).astype(np.int64) + 1 + 2 * _GRID_MARGIN_CELLS
    grid = Grid(origin_xy=(float(low[0]) - margin, float(low[1]) - margin), pixel_size=cell_size,
                shape=(int(cells[1]), int(cells[0])))
    if grid.num_cells > 200_000_000:
        raise InputError(f"cell size {cell_size * 1000:g} mm makes {grid.num_cells} cells over the "
                         f"{high[0] - low[0]:.2f} x {high[1] - low[1]:.2f} m reference; use a larger cell size")
    flat, row, col = _row_col(grid, points)
    has_points = np.zeros(grid.num_cells, dtype=bool)
    has_points[flat] = True
    # An unbalanced tree with larger leaves builds about twice as fast and queries as fast here
    # (measured in benchmarks/autolabel.py).
    tree = cKDTree(_search_points(searched, row, col), leafsize=32, balanced_tree=False,
                   compact_nodes=False)
    return EmptyReference(points=points, grid=grid, has_points=has_points.reshape(grid.shape),
                          num_scans=len(empty_clouds), smoothing=smoothing, _tree=tree,
                          _searched=np.asarray(searched, dtype=np.float64))


def label_by_difference(filled_points: np.ndarray, reference: EmptyReference, *, d_max: float,
                        check_neighbours: bool = False, workers: int = -1) -> np.ndarray:
    """Equation 2: label each filled point BACKGROUND if an empty-bin point of its cell is within d_max.

    filled_points : (N, 3) float ndarray — metres, the reference's world frame, z up; NaN rows allowed.
    reference : the merged empty-bin scans (build_reference), whose grid cell size is s_gc.
    d_max : metres, 3-D Euclidean distance.
    check_neighbours : also accept empty-bin points of the 8 neighbouring cells, so a point near a cell
        border is not called workpiece only because its own cell's reference points lie across it.
    workers : threads for the KD-tree query (-1 = all cores).

    Returns (N,) uint8: BACKGROUND, WORKPIECE, or IGNORE for rows with a NaN. A point whose cell has no
    reference point (the empty scans never saw that spot, or it lies outside the empty bin) gets WORKPIECE.

    >>> ref = build_reference([np.array([[0.0, 0.0, 0.0], [0.002, 0.0, 0.0]])], cell_size=0.002)
    >>> pts = np.array([[0.0, 0.0, 0.001], [0.0, 0.0, 0.01], [0.0011, 0.0, 0.0], [np.nan, 0, 0]])
    >>> label_by_difference(pts, ref, d_max=0.003).tolist()
    [0, 1, 0, 255]
    """
    filled_points = _check_points(filled_points, "filled points")
    if not isinstance(reference, EmptyReference):
        raise TypeError(f"reference must be an EmptyReference, got {type(reference).__name__}; "
                        "build it with build_reference(empty_clouds, cell_size=...)")
    d_max = _check_length(d_max, "d_max", MAX_D_MAX)
    labels = np.full(len(filled_points), IGNORE, dtype=np.uint8)
    finite = np.flatnonzero(np.isfinite(filled_points).all(axis=1))
    labels[finite] = WORKPIECE
    flat, row, col = _row_col(reference.grid, filled_points[finite])
    inside = flat >= 0
    points, row, col, index = filled_points[finite][inside], row[inside], col[inside], finite[inside]
    is_background = np.zeros(len(points), dtype=bool)
    if check_neighbours and d_max <= reference.cell_size:
        # Any empty point within d_max <= s_gc lies in the point's own cell or one of the 8 around it, so
        # the rule with neighbours is a plain radius test: one query instead of nine, same labels.
        distance, _ = reference._plain_tree().query(points, k=1, distance_upper_bound=d_max, workers=workers)
        labels[index[np.isfinite(distance)]] = BACKGROUND
        return labels
    shifts = [(0, 0)] + ([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
                         if check_neighbours else [])
    for d_row, d_col in shifts:
        todo = ~is_background
        # The query point is moved as if it lay in the neighbour cell: its offset to that cell's
        # reference points is then its true 3-D offset.
        query = _search_points(points[todo], row[todo] + d_row, col[todo] + d_col)
        distance, _ = reference._tree.query(query, k=1, distance_upper_bound=d_max, workers=workers)
        is_background[np.flatnonzero(todo)[np.isfinite(distance)]] = True
    labels[index[is_background]] = BACKGROUND
    return labels


#: A cell whose middle 80 % of heights spread over more than this is not a flat surface (a wall seen at
#: an angle, a step) and keeps its raw heights in smooth_heights: a median there would move the surface.
#: 6 mm holds the noise of a structured-light sensor at 2-3 m (sigma up to about 2 mm) on a flat floor.
MAX_FLAT_SPREAD = 0.006


def smooth_heights(points: np.ndarray, *, cell_size: float, max_spread: float = MAX_FLAT_SPREAD) -> np.ndarray:
    """Replace each point's z by the median z of the points in its XY cell (size cell_size, metres), in
    cells that are flat: whose 10th to 90th percentile heights lie within max_spread (metres).

    points : (N, 3) float ndarray — metres, z up; NaN rows stay NaN. Returns a new (N, 3) float32 array
    with x and y unchanged. Used on the merged empty-bin scans: the median of a cell's points is the bin's
    surface there, with the sensor noise cut (see docs/LABELLING.md for the figures).

    >>> smooth_heights(np.array([[0, 0, 0.0], [0.001, 0, 0.003], [0.002, 0, 0.001], [0.05, 0, 0.007],
    ...                          [0.1, 0, 0.0], [0.1, 0, 0.02]]), cell_size=0.01)[:, 2].astype(float).round(3).tolist()
    [0.001, 0.001, 0.001, 0.007, 0.0, 0.02]
    """
    points = _check_points(points, "points")
    cell_size = _check_length(cell_size, "smoothing cell size", MAX_CELL_SIZE)
    out = np.asarray(points, dtype=np.float32).copy()
    finite = np.flatnonzero(np.isfinite(out).all(axis=1))
    if len(finite) == 0:
        return out
    # Cells on multiples of cell_size in the world frame, so that every empty scan of a bin is smoothed
    # over the very same cells.
    low = np.floor(out[finite, :2].min(axis=0) / cell_size) * cell_size
    cells = np.floor((out[finite, :2].max(axis=0) - low) / cell_size + 0.5).astype(np.int64) + 1
    grid = Grid(origin_xy=(float(low[0]), float(low[1])), pixel_size=cell_size, shape=(int(cells[1]), int(cells[0])))
    cell = grid.cells_of(out[finite])
    z = out[finite, 2]
    # Sorting by (cell, z) puts every cell's heights in order: its median and percentiles are positions.
    order = np.lexsort((z, cell))
    sorted_cell, sorted_z = cell[order], z[order]
    starts = np.flatnonzero(np.r_[True, sorted_cell[1:] != sorted_cell[:-1]])
    counts = np.diff(np.r_[starts, len(order)])
    medians = sorted_z[starts + (counts - 1) // 2]
    spread = sorted_z[starts + (9 * (counts - 1) + 9) // 10] - sorted_z[starts + (counts - 1) // 10]
    flat = np.repeat(spread <= max_spread, counts)
    smoothed = sorted_z.copy()
    smoothed[flat] = np.repeat(medians, counts)[flat]
    result = np.empty_like(z)
    result[order] = smoothed
    out[finite, 2] = result
    return out


def remove_isolated(points: np.ndarray, labels: np.ndarray, *, radius: float, min_neighbours: int,
                    workers: int = -1) -> np.ndarray:
    """Turn WORKPIECE points with fewer than min_neighbours other WORKPIECE points within radius (3-D,
    metres) into BACKGROUND: flying pixels and noise spikes of the filled scan, which equation 2 calls
    workpiece since no empty-bin point is near them. Not in the paper; see docs/LABELLING.md.

    points : (N, 3) float ndarray — metres; labels : (N,) uint8. min_neighbours 0 returns a copy.
    Returns a new (N,) uint8 array.

    >>> pts = np.array([[0, 0, 0], [0.001, 0, 0], [0, 0.001, 0], [0.5, 0, 0]], float)
    >>> remove_isolated(pts, np.ones(4, np.uint8), radius=0.005, min_neighbours=2).tolist()
    [1, 1, 1, 0]
    """
    from scipy.spatial import cKDTree

    points = _check_points(points, "points")
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise InputError(f"labels must have shape ({len(points)},), got {labels.shape}")
    if isinstance(min_neighbours, bool) or int(min_neighbours) != min_neighbours or min_neighbours < 0:
        raise InputError(f"min neighbours must be a non-negative integer, got {min_neighbours!r}")
    out = labels.astype(np.uint8, copy=True)
    if min_neighbours == 0:
        return out
    radius = _check_length(radius, "isolation radius", MAX_CELL_SIZE)
    workpiece = np.flatnonzero(out == WORKPIECE)
    if len(workpiece) == 0:
        return out
    tree = cKDTree(points[workpiece])
    # Each point counts itself, hence the + 1.
    counts = tree.query_ball_point(points[workpiece], radius, return_length=True, workers=workers)
    out[workpiece[counts < int(min_neighbours) + 1]] = BACKGROUND
    return out


def unreferenced_fraction(filled_points: np.ndarray, reference: EmptyReference) -> float:
    """Fraction of the finite filled points whose cell holds no empty-bin point (or lies off the grid).

    Those points are WORKPIECE by equation 2 whatever their height, so a large fraction means the empty
    scans miss part of the bin (record more of them) or the scans are not aligned.
    """
    filled_points = _check_points(filled_points, "filled points")
    finite = filled_points[np.isfinite(filled_points).all(axis=1)]
    if len(finite) == 0:
        return 0.0
    flat = reference.grid.cells_of(finite)
    has = np.zeros(len(flat), dtype=bool)
    has[flat >= 0] = reference.has_points.ravel()[flat[flat >= 0]]
    return float(1.0 - has.mean())


def _xy_box(points: np.ndarray) -> np.ndarray:
    finite = points[np.isfinite(points).all(axis=1)]
    return np.concatenate([finite[:, :2].min(axis=0), finite[:, :2].max(axis=0)])


def xy_overlap(points: np.ndarray, reference_points: np.ndarray) -> float:
    """Area of the intersection of the two XY bounding boxes over the area of the first one's box."""
    box, ref = _xy_box(points), _xy_box(reference_points)
    width = min(box[2], ref[2]) - max(box[0], ref[0])
    height = min(box[3], ref[3]) - max(box[1], ref[1])
    area = max(box[2] - box[0], 1e-12) * max(box[3] - box[1], 1e-12)
    return float(max(width, 0.0) * max(height, 0.0) / area)


#: A filled scan must overlap the reference's XY box by this much and match it in at least this
#: fraction of its points; real bin scenes always show some floor or rim, so less means another bin,
#: another frame or other units.
MIN_XY_OVERLAP = 0.5
MIN_BACKGROUND_FRACTION = 0.01


def check_alignment(name: str, filled_points: np.ndarray, labels: np.ndarray, reference: EmptyReference) -> None:
    """Raise InputError when a filled scan is grossly misaligned with the empty-bin reference.

    name : how to call the scan in the message (its file). labels : (N,) from label_by_difference.
    """
    finite = np.isfinite(filled_points).all(axis=1)
    if not finite.any():
        raise InputError(f"filled scan {name} must hold finite points, got none")
    overlap = xy_overlap(filled_points, reference.points)
    hint = ("; the empty and filled scans must show the same bin position in the same frame and units "
            "(check --units, --extrinsics and --frame)")
    if overlap < MIN_XY_OVERLAP:
        raise InputError(f"filled scan {name} must overlap the empty-bin scans in XY, got {overlap:.0%} of its "
                         f"extent inside theirs{hint}")
    matched = float((labels[finite] == BACKGROUND).mean())
    if matched < MIN_BACKGROUND_FRACTION:
        raise InputError(f"filled scan {name} must match the empty bin somewhere (its floor or rim), got only "
                         f"{matched:.2%} of its points within d_max of the empty-bin scans{hint}")
