"""Data types passed between the pipeline stages, and the label constants.

PointCloud -> (projection) -> DepthMap on a Grid -> (filling) -> (framing) -> network -> mask -> point labels.
Arrays stay numpy arrays; these frozen dataclasses only carry metadata that must travel with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from binseg._checks import InputError

BACKGROUND = 0
WORKPIECE = 1
IGNORE = 255
CLASS_NAMES = ("background", "workpiece")
#: The simulator's per-point semantic classes (cloud.npz "semantic"), by value; 4-6 are randomized cells'
#: surroundings (simulation/surroundings.py). All but "workpiece" are labelled background.
SEMANTIC_CLASSES = {0: "none", 1: "floor", 2: "bin", 3: "workpiece", 4: "neighbour bin", 5: "clutter", 6: "robot"}
#: Length units a file may be in, as metres per unit (read_cloud's --units, CAD files).
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}

#: Total downsampling of the networks (FCN-8s: five 2x poolings); frame sizes must be a multiple.
NETWORK_STRIDE = 32
#: The paper's network input size s_r (pixels).
DEFAULT_FRAME_SIZE = 800
#: The paper's resolution factor r (metres per pixel).
DEFAULT_PIXEL_SIZE = 0.001


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of an (N, 3) array whose three coordinates are finite.

    Summing the columns is 10x faster than isfinite(points).all(axis=1) (a NaN or inf makes the sum
    non-finite; coordinates near 1e38 would too, and are no real measurement). Float (N, 3) arrays go
    through one compiled pass where numba is installed (binseg.projection._kernels), 2-3x faster again.
    """
    if points.ndim == 2 and points.shape[1] == 3 and points.dtype in (np.float32, np.float64):
        from binseg.projection import _kernels

        kernels = _kernels.get()
        if kernels is not None:
            out = np.empty(len(points), dtype=bool)
            kernels["finite_rows"](np.ascontiguousarray(points).reshape(-1), out)
            return out
    with np.errstate(invalid="ignore", over="ignore"):
        return np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A cloud in a z-up frame (bin floor low, workpieces high).

    points : (N, 3) float32 ndarray — metres, z up. Rows with a NaN are missing measurements
        (kept so that labels come back in input order); they are never projected.
    organized_shape : (H, W) of an organized sensor cloud, or None. N == H * W when given.
    labels : (N,) uint8 ndarray (BACKGROUND / WORKPIECE / IGNORE) or None.
    """

    points: np.ndarray
    organized_shape: tuple[int, int] | None = None
    labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        points = np.asarray(self.points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise InputError(f"points must have shape (N, 3), got {points.shape}")
        if not np.issubdtype(points.dtype, np.number):
            raise InputError(f"points must be numeric, got dtype {points.dtype}")
        points = np.ascontiguousarray(points, dtype=np.float32)
        points.flags.writeable = False
        object.__setattr__(self, "points", points)
        if self.organized_shape is not None:
            rows, cols = (int(v) for v in self.organized_shape)
            if rows * cols != len(points):
                raise InputError(
                    f"organized_shape {rows}x{cols} does not match the {len(points)} points"
                )
            object.__setattr__(self, "organized_shape", (rows, cols))
        if self.labels is not None:
            labels = np.asarray(self.labels)
            if labels.shape != (len(points),):
                raise InputError(
                    f"labels must have shape ({len(points)},), got {labels.shape}"
                )
            object.__setattr__(self, "labels", labels.astype(np.uint8, copy=False))

    @property
    def num_points(self) -> int:
        return len(self.points)

    @property
    def is_valid(self) -> np.ndarray:
        """(N,) bool, read-only: rows with three finite coordinates. Computed once (the points are
        read-only): the pipeline asks twice, and at 5 M points each pass costs milliseconds."""
        valid = self.__dict__.get("_is_valid")
        if valid is None:
            valid = finite_rows(self.points)
            valid.flags.writeable = False
            object.__setattr__(self, "_is_valid", valid)
        return valid


@dataclass(frozen=True)
class Grid:
    """An XY grid in the cloud frame: the only place where metres become pixels.

    origin_xy : (x, y) of the CENTRE of cell (0, 0), metres.
    pixel_size : metres per cell (square cells), the paper's resolution factor r.
    shape : (rows, cols); rows follow +y, cols follow +x.
    """

    origin_xy: tuple[float, float]
    pixel_size: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if not (np.isfinite(self.pixel_size) and self.pixel_size > 0):
            raise InputError(f"pixel_size must be a positive number of metres, got {self.pixel_size}")
        rows, cols = (int(v) for v in self.shape)
        if rows < 1 or cols < 1:
            raise InputError(f"grid shape must be at least 1x1, got {self.shape}")
        object.__setattr__(self, "shape", (rows, cols))
        object.__setattr__(self, "origin_xy", (float(self.origin_xy[0]), float(self.origin_xy[1])))
        object.__setattr__(self, "pixel_size", float(self.pixel_size))

    @property
    def num_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    def cells_of(self, xy: np.ndarray) -> np.ndarray:
        """Flat cell index (row * cols + col) of each point; -1 outside the grid or not finite.

        xy : (N, 2) or (N, 3) float ndarray, metres (a third column is ignored).

        >>> grid = Grid(origin_xy=(0.0, 0.0), pixel_size=0.5, shape=(2, 3))
        >>> grid.cells_of(np.array([[0.0, 0.0], [1.1, 0.4], [0.0, 0.6], [5.0, 0.0]])).tolist()
        [0, 5, 3, -1]
        """
        xy = np.asarray(xy)
        # float64 so that a 0.5 mm grid 2 m from the origin still rounds exactly: under NumPy 2 a float32
        # array minus a Python float stays float32, so cast the coordinates first.
        x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
        col = np.floor((x - self.origin_xy[0]) / self.pixel_size + 0.5)
        row = np.floor((y - self.origin_xy[1]) / self.pixel_size + 0.5)
        rows, cols = self.shape
        with np.errstate(invalid="ignore"):
            inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        flat = np.full(len(xy), -1, dtype=np.int64)
        flat[inside] = row[inside].astype(np.int64) * cols + col[inside].astype(np.int64)
        return flat

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x of each column, y of each row), metres: (cols,) and (rows,) float64."""
        rows, cols = self.shape
        x = self.origin_xy[0] + self.pixel_size * np.arange(cols)
        y = self.origin_xy[1] + self.pixel_size * np.arange(rows)
        return x, y

    def to_json(self) -> dict:
        return {"origin_xy": list(self.origin_xy), "pixel_size": self.pixel_size, "shape": list(self.shape)}

    @classmethod
    def from_json(cls, record: dict) -> "Grid":
        return cls(origin_xy=tuple(record["origin_xy"]), pixel_size=record["pixel_size"],
                   shape=tuple(record["shape"]))


@dataclass(frozen=True, eq=False)
class DepthMap:
    """Orthographic height map of a cloud, with the exact point <-> cell correspondence.

    depth : (rows, cols) float32 — z of the highest point in each cell, metres; NaN = empty cell.
    grid : the Grid that produced it.
    winner : (rows, cols) int64 — index (into the input cloud) of the point that won each cell; -1 = empty.
    point_cell : (N,) int64 — flat cell index of every input point; -1 = not projected
        (missing coordinates or outside the grid).
    """

    depth: np.ndarray
    grid: Grid
    winner: np.ndarray
    point_cell: np.ndarray

    @property
    def is_empty(self) -> np.ndarray:
        """(rows, cols) bool: cells that no point fell into."""
        return self.winner < 0


@dataclass(frozen=True)
class Framing:
    """Placement of a grid-shaped map in the network frame by zero-padding or cropping.

    grid_shape : (rows, cols) of the map.
    frame_size : the model's frame side s_r, pixels: the frame is that square unless it grew (frame_shape).
    offset : (row, col) of grid cell (0, 0) inside the frame; negative where the map was cropped.
    frame_shape : (rows, cols) of the frame: (frame_size, frame_size) unless the frame grew to hold a larger map
        (framing.fit_frame with max_frame_size), then the smallest multiples of 32 that hold it.
    """

    grid_shape: tuple[int, int]
    frame_size: int
    offset: tuple[int, int]
    frame_shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        shape = (self.frame_size, self.frame_size) if self.frame_shape is None else self.frame_shape
        object.__setattr__(self, "frame_shape", (int(shape[0]), int(shape[1])))

    def _overlap(self) -> tuple[slice, slice, slice, slice]:
        (rows, cols), (size_rows, size_cols), (row0, col0) = self.grid_shape, self.frame_shape, self.offset
        frame_rows = slice(max(row0, 0), min(row0 + rows, size_rows))
        frame_cols = slice(max(col0, 0), min(col0 + cols, size_cols))
        grid_rows = slice(frame_rows.start - row0, frame_rows.stop - row0)
        grid_cols = slice(frame_cols.start - col0, frame_cols.stop - col0)
        return frame_rows, frame_cols, grid_rows, grid_cols

    def to_frame(self, grid_array: np.ndarray, fill_value=0) -> np.ndarray:
        """(rows, cols, ...) array -> frame_shape + (...) array; padding gets fill_value, no interpolation."""
        if grid_array.shape[:2] != self.grid_shape:
            raise InputError(f"array shape {grid_array.shape[:2]} does not match grid shape {self.grid_shape}")
        frame_rows, frame_cols, grid_rows, grid_cols = self._overlap()
        out = np.full(self.frame_shape + grid_array.shape[2:], fill_value, dtype=grid_array.dtype)
        out[frame_rows, frame_cols] = grid_array[grid_rows, grid_cols]
        return out

    def from_frame(self, frame_array: np.ndarray, fill_value=0) -> np.ndarray:
        """frame_shape + (...) array -> (rows, cols, ...) array; cropped-away cells get fill_value."""
        if frame_array.shape[:2] != self.frame_shape:
            raise InputError(
                f"frame shape {frame_array.shape[:2]} does not match the frame {self.frame_shape[0]}x{self.frame_shape[1]}"
            )
        frame_rows, frame_cols, grid_rows, grid_cols = self._overlap()
        out = np.full(self.grid_shape + frame_array.shape[2:], fill_value, dtype=frame_array.dtype)
        out[grid_rows, grid_cols] = frame_array[frame_rows, frame_cols]
        return out

    def grid_in_frame(self) -> np.ndarray:
        """frame_shape bool: frame pixels that hold a grid cell (False = padding)."""
        return self.to_frame(np.ones(self.grid_shape, dtype=bool), fill_value=False)

    def cells_in_frame(self) -> np.ndarray:
        """(rows, cols) bool: grid cells the frame holds (False = cropped away)."""
        frame_rows, frame_cols, grid_rows, grid_cols = self._overlap()
        out = np.zeros(self.grid_shape, dtype=bool)
        out[grid_rows, grid_cols] = True
        return out

    def to_json(self) -> dict:
        return {"grid_shape": list(self.grid_shape), "frame_size": self.frame_size, "offset": list(self.offset),
                "frame_shape": list(self.frame_shape)}
