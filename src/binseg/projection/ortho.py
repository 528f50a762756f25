"""Orthographic projection (stage 1) and its inverse (stage 5): the highest point wins a cell, and every
point keeps its cell, so labels go from points to pixels and back exactly.

Two implementations give identical results: one compiled pass over the points (projection/_kernels.py,
numba) where numba is installed, else numpy (_cloud_to_depth_numpy, _cells_to_labels_numpy)."""

from __future__ import annotations

import numpy as np

from binseg._checks import InputError
from binseg.projection import _kernels
from binseg.types import BACKGROUND, IGNORE, DepthMap, Grid, finite_rows

#: Point dtypes the compiled kernels take (others, e.g. integer coordinates, go through numpy).
_KERNEL_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def cloud_to_depth(points: np.ndarray, grid: Grid) -> DepthMap:
    """Project points onto the grid; each cell keeps the z of its highest point.

    points : (N, 3) float32 ndarray — metres, z up; rows with a non-finite coordinate (as
        types.finite_rows) and points outside the grid are not projected.
    Returns a DepthMap with depth (rows, cols) float32 (NaN = empty), the winning point of every cell and
    the cell of every point. Heights are compared in float32; ties in z go to the point with the larger index.

    >>> grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(1, 2))
    >>> dm = cloud_to_depth(np.array([[0, 0, 1.0], [0.2, 0, 3.0], [5, 5, 9.0]], np.float32), grid)
    >>> dm.depth.tolist(), dm.winner.tolist(), dm.point_cell.tolist()
    ([[3.0, nan]], [[1, -1]], [0, 0, -1])
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {points.shape}")
    kernels = _kernels.get() if points.dtype in _KERNEL_DTYPES else None
    if kernels is None:
        return _cloud_to_depth_numpy(points, grid)
    return _cloud_to_depth_compiled(points, grid, kernels)


def _cloud_to_depth_compiled(points: np.ndarray, grid: Grid, kernels: dict) -> DepthMap:
    """One pass of the kernel, or consecutive parts of the cloud projected on threads, each into a map of its
    own, merged cell by cell as if one pass had run (ties keep going to the larger index)."""
    num_cells = grid.num_cells
    top = np.full(num_cells, -np.inf, dtype=np.float32)
    winner = np.full(num_cells, -1, dtype=np.int64)
    point_cell = np.empty(len(points), dtype=np.int64)
    rows, cols = grid.shape
    flat = _flat(points)
    parts = _kernels.num_parts(len(points), num_cells)
    tops = top[None] if parts == 1 else np.full((parts, num_cells), -np.inf, dtype=np.float32)
    winners = winner[None] if parts == 1 else np.full((parts, num_cells), -1, dtype=np.int64)
    bounds = _kernels.part_bounds(len(points), parts)

    def project_part(part, start, stop):
        kernels["project"](flat[3 * start:3 * stop], grid.origin_xy[0], grid.origin_xy[1], grid.pixel_size, rows,
                           cols, tops[part], winners[part], point_cell[start:stop], start)

    _kernels.run_parts(project_part, bounds)
    if parts > 1:
        _kernels.run_parts(lambda _, start, stop: kernels["merge_parts"](tops, winners, top, winner, start, stop),
                           _kernels.part_bounds(num_cells, parts))
    top[winner < 0] = np.nan
    return DepthMap(depth=top.reshape(grid.shape), grid=grid, winner=winner.reshape(grid.shape),
                    point_cell=point_cell)


def _flat(points: np.ndarray) -> np.ndarray:
    """The (3 N,) view of (N, 3) points the kernels take (a C-ordered copy first where they are not)."""
    return np.ascontiguousarray(points).reshape(-1)


def _cloud_to_depth_numpy(points: np.ndarray, grid: Grid) -> DepthMap:
    """cloud_to_depth with numpy only (about ten passes over the points, and np.maximum.at)."""
    cell = grid.cells_of(points)
    # A row whose x and y are finite but not its z is missing too (cells_of looks at x and y only).
    not_finite = ~finite_rows(points)
    if not_finite.any():
        cell[not_finite] = -1
    if cell.min(initial=0) >= 0:  # the usual case, a grid fitted to the cloud: skip the gathers
        inside, inside_cell, z = np.arange(len(cell)), cell, points[:, 2].astype(np.float32, copy=False)
    else:
        inside = np.flatnonzero(cell >= 0)
        inside_cell = cell[inside]
        z = points[inside, 2].astype(np.float32)
    top = np.full(grid.num_cells, -np.inf, dtype=np.float32)
    np.maximum.at(top, inside_cell, z)
    # Only points that reach their cell's maximum compete for the winner slot (few: about one per cell).
    is_top = z == top[inside_cell]
    winner = np.full(grid.num_cells, -1, dtype=np.int64)
    np.maximum.at(winner, inside_cell[is_top], inside[is_top])
    # The winner's own height (top equals it, up to the sign of a zero, which np.maximum leaves open).
    depth = np.full(grid.num_cells, np.nan, dtype=np.float32)
    has_point = winner >= 0
    depth[has_point] = points[winner[has_point], 2]
    return DepthMap(depth=depth.reshape(grid.shape), grid=grid, winner=winner.reshape(grid.shape),
                    point_cell=cell)


def mask_to_labels(mask: np.ndarray, depth_map: DepthMap, *, outside_label: int = BACKGROUND) -> np.ndarray:
    """Every point takes the label of its cell (all points of a cell, not only the highest).

    mask : (rows, cols) bool or uint8 ndarray on depth_map.grid (True / 1 = workpiece).
    Returns (N,) uint8 in input order; points that were not projected (NaN, outside the grid) get
    outside_label (BACKGROUND by default, as the paper's re-padding does).
    """
    mask = np.asarray(mask)
    if mask.shape != depth_map.grid.shape:
        raise InputError(f"mask shape {mask.shape} does not match grid shape {depth_map.grid.shape}")
    return cells_to_labels(mask.astype(np.uint8).ravel(), depth_map.point_cell, outside_label=outside_label)


def cells_to_labels(cell_labels: np.ndarray, point_cell: np.ndarray, *, outside_label: int = BACKGROUND) -> np.ndarray:
    """(num_cells,) labels, (N,) flat cell per point (-1 = none) -> (N,) uint8 point labels."""
    point_cell = np.asarray(point_cell)
    kernels = _kernels.get() if point_cell.ndim == 1 and point_cell.dtype == np.int64 else None
    if kernels is None:
        return _cells_to_labels_numpy(cell_labels, point_cell, outside_label=outside_label)
    cell_labels = np.asarray(cell_labels)
    if cell_labels.ndim != 1:
        return _cells_to_labels_numpy(cell_labels, point_cell, outside_label=outside_label)
    table = np.empty(len(cell_labels) + 1, dtype=np.uint8)
    table[:-1], table[-1] = cell_labels, outside_label
    labels = np.empty(len(point_cell), dtype=np.uint8)
    bounds = _kernels.part_bounds(len(point_cell), _kernels.num_parts(len(point_cell)))
    largest = max(_kernels.run_parts(lambda _, start, stop: kernels["cells_to_labels"](
        table, point_cell[start:stop], labels[start:stop]), bounds))
    if largest >= len(cell_labels):  # as numpy's indexing would
        raise IndexError(f"point_cell holds cell {largest}, but there are only {len(cell_labels)} cells")
    return labels


def _cells_to_labels_numpy(cell_labels: np.ndarray, point_cell: np.ndarray, *,
                           outside_label: int = BACKGROUND) -> np.ndarray:
    labels = np.full(len(point_cell), outside_label, dtype=np.uint8)
    projected = point_cell >= 0
    labels[projected] = cell_labels[point_cell[projected]]
    return labels


def labels_to_cells(point_labels: np.ndarray, depth_map: DepthMap, *, empty_label: int = IGNORE) -> np.ndarray:
    """A cell takes the label of its winning (highest) point; empty cells get empty_label.

    point_labels : (N,) uint8 ndarray in input order. Returns (rows, cols) uint8.
    """
    point_labels = np.asarray(point_labels)
    if point_labels.shape != depth_map.point_cell.shape:
        raise InputError(
            f"point labels must have shape {depth_map.point_cell.shape}, got {point_labels.shape}"
        )
    winner = depth_map.winner
    cells = np.full(winner.shape, empty_label, dtype=np.uint8)
    has_point = winner >= 0
    cells[has_point] = point_labels[winner[has_point]]
    return cells
