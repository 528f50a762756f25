"""Label corrections as pure functions: (rows, cols) uint8 label map + an edit -> a new label map, and
the corrected map -> the scan's point labels. The web page sends its edit log; app.py replays it here.

Label maps are on the scan's Grid (row 0 = lowest y), values BACKGROUND / WORKPIECE / IGNORE; IGNORE cells
(nothing known there) are never edited. Rows and cols are integer cell indices.
"""

from __future__ import annotations

import numpy as np

from binseg._checks import InputError
from binseg.types import BACKGROUND, IGNORE, WORKPIECE

TOOLS = ("rectangle", "brush")
#: Largest brush radius, cells; and most points in one brush stroke (a guard against a runaway page).
MAX_BRUSH_RADIUS = 100
MAX_STROKE_POINTS = 100_000
#: Most operations in one saved edit log, and most cell visits replaying it may cost (edit_work): a few
#: seconds of work at most, so one request can neither exhaust memory nor hold the store's lock for long.
MAX_OPERATIONS = 2_000
MAX_EDIT_WORK = 50_000_000


class EditTooLarge(InputError):
    """An edit log over MAX_OPERATIONS or MAX_EDIT_WORK (the server answers 413)."""


def _check_map(cells: np.ndarray) -> np.ndarray:
    cells = np.asarray(cells)
    if cells.ndim != 2 or cells.dtype != np.uint8:
        raise InputError(f"label map must be a (rows, cols) uint8 array, got {cells.dtype} {cells.shape}")
    return cells


def _check_label(label) -> int:
    if isinstance(label, bool) or label not in (BACKGROUND, WORKPIECE):
        raise InputError(f"label must be {BACKGROUND} (background) or {WORKPIECE} (workpiece), got {label!r}")
    return int(label)


def apply_rectangle(cells: np.ndarray, *, rows: tuple[int, int], cols: tuple[int, int], label: int) -> np.ndarray:
    """Turn the cells of the other class inside a rectangle into `label` (corners inclusive, in any order,
    clipped to the map). The paper's operation is label=BACKGROUND: workpiece pixels become background.

    >>> cells = np.array([[1, 1, 0], [1, 255, 1]], np.uint8)
    >>> apply_rectangle(cells, rows=(1, 0), cols=(0, 1), label=0).tolist()
    [[0, 0, 0], [0, 255, 1]]
    """
    cells, label = _check_map(cells), _check_label(label)
    (row0, row1), (col0, col1) = sorted(int(v) for v in rows), sorted(int(v) for v in cols)
    out = cells.copy()
    window = out[max(row0, 0):max(row1 + 1, 0), max(col0, 0):max(col1 + 1, 0)]
    window[window == (WORKPIECE if label == BACKGROUND else BACKGROUND)] = label
    return out


def brush_footprint(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """(row offsets, col offsets) of the cells within radius of a centre cell: d_row^2 + d_col^2 <= r^2.

    >>> [len(v) for v in brush_footprint(1)]
    [5, 5]
    """
    d_row, d_col = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    inside = d_row ** 2 + d_col ** 2 <= radius ** 2
    return d_row[inside], d_col[inside]


def apply_brush(cells: np.ndarray, *, points: np.ndarray, radius: int, label: int) -> np.ndarray:
    """Paint `label` on the disks of the given radius (cells) around each stroke point (row, col).

    points : (K, 2) int — cell indices; the page sends every cell its stroke passes through.
    IGNORE cells stay IGNORE; disks are clipped to the map.

    >>> apply_brush(np.zeros((3, 4), np.uint8), points=np.array([[1, 1]]), radius=1, label=1).tolist()
    [[0, 1, 0, 0], [1, 1, 1, 0], [0, 1, 0, 0]]
    """
    cells, label = _check_map(cells), _check_label(label)
    points, radius = _check_stroke(points, radius)
    out = cells.copy()
    out[brush_cells(cells.shape, points, radius) & (out != IGNORE)] = label
    return out


def _check_stroke(points, radius) -> tuple[np.ndarray, int]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 2 or not 1 <= len(points) <= MAX_STROKE_POINTS:
        raise InputError(f"brush points must be a list of 1..{MAX_STROKE_POINTS} [row, col] pairs, "
                         f"got shape {points.shape}")
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer, float)) or int(radius) != radius or not (
            0 <= radius <= MAX_BRUSH_RADIUS):
        raise InputError(f"brush radius must be an integer number of cells in 0..{MAX_BRUSH_RADIUS}, got {radius!r}")
    return points.astype(np.int64), int(radius)


def brush_cells(shape: tuple[int, int], points: np.ndarray, radius: int) -> np.ndarray:
    """(rows, cols) bool: the cells within radius of any stroke point (d_row^2 + d_col^2 <= radius^2).

    Two exact ways, whichever visits fewer cells: stamping the disk at each point (points x disk cells), or
    the Euclidean distance transform of the map padded by the radius (a pass over the padded map, whatever
    the number of points).

    >>> brush_cells((2, 3), np.array([[0, 0]]), 1).astype(int).tolist()
    [[1, 1, 0], [1, 0, 0]]
    """
    rows, cols = shape
    d_row, d_col = brush_footprint(radius)
    if len(points) * len(d_row) <= (rows + 2 * radius) * (cols + 2 * radius):
        row, col = (points[:, :1] + d_row).ravel(), (points[:, 1:] + d_col).ravel()
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        covered = np.zeros(shape, dtype=bool)
        covered[row[inside], col[inside]] = True
        return covered
    from scipy.ndimage import distance_transform_edt

    # Points farther than the radius off the map cannot reach it; the rest are seeds on the padded map.
    padded = (points >= -radius).all(axis=1) & (points[:, 0] < rows + radius) & (points[:, 1] < cols + radius)
    is_far = np.ones((rows + 2 * radius, cols + 2 * radius), dtype=bool)
    is_far[points[padded, 0] + radius, points[padded, 1] + radius] = False
    if is_far.all():
        return np.zeros(shape, dtype=bool)
    distance = distance_transform_edt(is_far)[radius:radius + rows, radius:radius + cols]
    # Squared distances are integers; +0.5 absorbs the sqrt's rounding.
    return distance ** 2 <= radius ** 2 + 0.5


def edit_work(shape: tuple[int, int], operations: list) -> int:
    """Cells visited replaying a validated edit log on a map of this shape: per operation a copy of the map,
    plus the rectangle's area or the cheaper of the brush's two ways (see brush_cells). Footprints cost as much."""
    rows, cols = shape
    work = 0
    for operation in operations:
        work += rows * cols
        if operation["tool"] == "brush":
            radius = int(operation["radius"])
            work += min(len(operation["points"]) * len(brush_footprint(radius)[0]),
                        (rows + 2 * radius) * (cols + 2 * radius))
    return work


def _integer_pair(value, what: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise InputError(f"{what} must be a pair of integers, got {value!r}")
    return int(value[0]), int(value[1])


def apply_operations(cells: np.ndarray, operations: list) -> np.ndarray:
    """Replay the page's edit log in order on a label map.

    operations : list of dicts, each
        {"tool": "rectangle", "rows": [r0, r1], "cols": [c0, c1], "label": 0 | 1} or
        {"tool": "brush", "points": [[r, c], ...], "radius": r, "label": 0 | 1}.
    Raises EditTooLarge (an InputError) before any work when the log is over MAX_OPERATIONS or MAX_EDIT_WORK.

    >>> apply_operations(np.ones((2, 2), np.uint8), [{"tool": "rectangle", "rows": [0, 0], "cols": [0, 1],
    ...                                                "label": 0}]).tolist()
    [[0, 0], [1, 1]]
    """
    out = _check_map(cells).copy()
    for edit in _parse_operations(out.shape, operations):
        if edit["tool"] == "rectangle":
            out = apply_rectangle(out, rows=edit["rows"], cols=edit["cols"], label=edit["label"])
        else:
            out = apply_brush(out, points=edit["points"], radius=edit["radius"], label=edit["label"])
    return out


def _parse_operations(shape: tuple[int, int], operations) -> list[dict]:
    """The edit log validated (points as (K, 2) int64 arrays), within MAX_OPERATIONS and MAX_EDIT_WORK."""
    if not isinstance(operations, list):
        raise InputError(f"operations must be a list, got {type(operations).__name__}")
    if len(operations) > MAX_OPERATIONS:
        raise EditTooLarge(f"operations must be at most {MAX_OPERATIONS} in one save, got {len(operations)}; "
                           "save more often")
    edits = []
    for index, operation in enumerate(operations):
        if not isinstance(operation, dict) or operation.get("tool") not in TOOLS:
            tool = operation.get("tool") if isinstance(operation, dict) else operation
            raise InputError(f"operation {index} must have a tool from {', '.join(TOOLS)}, got {tool!r}")
        try:
            label = _check_label(operation.get("label"))
            if operation["tool"] == "rectangle":
                edits.append({"tool": "rectangle", "label": label,
                              "rows": _integer_pair(operation.get("rows"), "rectangle rows"),
                              "cols": _integer_pair(operation.get("cols"), "rectangle cols")})
            else:
                points = operation.get("points")
                if not isinstance(points, list) or not all(isinstance(p, list) for p in points):
                    raise InputError(f"brush points must be a list of [row, col] pairs, got {points!r:.60}")
                pairs = np.array([_integer_pair(p, "a brush point") for p in points], dtype=np.int64).reshape(-1, 2)
                pairs, radius = _check_stroke(pairs, operation.get("radius"))
                edits.append({"tool": "brush", "label": label, "points": pairs, "radius": radius})
        except InputError as error:
            raise InputError(f"operation {index}: {error}") from None
    work = edit_work(shape, edits)
    if work > MAX_EDIT_WORK:
        raise EditTooLarge(f"the edit log must cost at most {MAX_EDIT_WORK:,} cell visits in one save, got "
                           f"{work:,} ({len(edits)} operations on a {shape[0]}x{shape[1]} map); save more often")
    return edits


def operation_footprint(shape: tuple[int, int], operations: list) -> np.ndarray:
    """(rows, cols) bool: the cells any operation of an edit log covers, whatever their label.

    >>> operation_footprint((2, 3), [{"tool": "rectangle", "rows": [0, 0], "cols": [1, 5], "label": 0}]).tolist()
    [[False, True, True], [False, False, False]]
    """
    covered = np.zeros(shape, dtype=bool)
    for edit in _parse_operations(shape, operations):  # validates the log exactly as apply_operations does
        if edit["tool"] == "rectangle":
            (row0, row1), (col0, col1) = sorted(edit["rows"]), sorted(edit["cols"])
            covered[max(row0, 0):max(row1 + 1, 0), max(col0, 0):max(col1 + 1, 0)] = True
        else:
            covered |= brush_cells(shape, edit["points"], edit["radius"])
    return covered


def relabel_points(point_labels: np.ndarray, point_cell: np.ndarray, cells: np.ndarray,
                   edited: np.ndarray) -> np.ndarray:
    """Carry a corrected label map back to the points: every point in an edited cell takes the cell's
    corrected label (also points hidden below the cell's highest one); every other point (untouched
    cells, NaN rows, points off the grid) keeps its own label.

    point_labels : (N,) uint8. point_cell : (N,) int64 flat cell of each point (-1 = none), from
    cloud_to_depth on the map's grid. cells : (rows, cols) uint8 corrected map. edited : (rows, cols) bool
    cells the edits covered (operation_footprint), or where the map changed.

    >>> relabel_points(np.array([1, 1, 0, 1], np.uint8), np.array([0, 0, 1, -1]),
    ...                np.array([[0, 1]], np.uint8), np.array([[True, True]])).tolist()
    [0, 0, 1, 1]
    """
    cells = _check_map(cells)
    edited = np.asarray(edited, dtype=bool)
    if edited.shape != cells.shape:
        raise InputError(f"edited cells shape {edited.shape} does not match the map shape {cells.shape}")
    if np.shape(point_labels) != np.shape(point_cell):
        raise InputError(f"point labels shape {np.shape(point_labels)} does not match {np.shape(point_cell)}")
    out = np.asarray(point_labels, dtype=np.uint8).copy()
    projected = np.flatnonzero(point_cell >= 0)
    moved = projected[edited.ravel()[point_cell[projected]]]
    new = cells.ravel()[point_cell[moved]]
    keep = new == IGNORE  # an IGNORE cell has no label to give
    out[moved[~keep]] = new[~keep]
    return out
