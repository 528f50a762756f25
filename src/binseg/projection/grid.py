"""Grid construction: the resolution factor r (pixel size) and the XY extent of the depth map."""

from __future__ import annotations

import math

import numpy as np

from binseg._checks import InputError, check_frame_size
from binseg.types import Grid, finite_rows

#: Candidate pixel sizes for the "auto" rule, metres (0.5 mm ... 10 mm).
PIXEL_SIZE_CHOICES = (0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.004, 0.005, 0.006, 0.008, 0.010)
PIXEL_SIZE_RULES = ("paper", "auto", "fixed")


def _cells_needed(extent: float, pixel_size: float) -> int:
    # Same rounding as Grid.cells_of: the farthest point lands in cell round(extent / r).
    return int(math.floor(extent / pixel_size + 0.5)) + 1


def choose_pixel_size(extent_xy: tuple[float, float], *, pixel_size: float = 0.001, frame_size: int = 800,
                      rule: str = "paper") -> float:
    """Pick the resolution factor r for a cloud spanning extent_xy (metres) and a frame of frame_size pixels.

    rule "paper": r, or 2r if both sides of the map exceed the frame at r (then the map may still be cropped).
    rule "auto": the smallest r from PIXEL_SIZE_CHOICES (and >= pixel_size) at which the whole map fits.
    rule "fixed": r as given; the map is cropped where it exceeds the frame.

    >>> choose_pixel_size((1.0, 0.9), pixel_size=0.001, frame_size=800)
    0.002
    >>> choose_pixel_size((1.0, 0.5), pixel_size=0.001, frame_size=800)
    0.001
    >>> choose_pixel_size((1.0, 0.5), pixel_size=0.001, frame_size=800, rule="auto")
    0.0015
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
    for candidate in sorted({c for c in PIXEL_SIZE_CHOICES if c >= pixel_size - 1e-12} | {float(pixel_size)}):
        if max(_cells_needed(width, candidate), _cells_needed(height, candidate)) <= frame_size:
            return float(candidate)
    largest = max(PIXEL_SIZE_CHOICES)
    raise InputError(
        f"the cloud spans {width:.3f} x {height:.3f} m, which does not fit a {frame_size}-pixel frame even at "
        f"{largest * 1000:g} mm per pixel; crop the cloud to the bin (--roi), or use a larger --frame-size"
    )


def fit_grid(points: np.ndarray, *, pixel_size: float = 0.001, frame_size: int = 800, rule: str = "paper",
             roi: tuple[float, float, float, float] | None = None) -> Grid:
    """The grid covering the XY bounding box of the finite points (or the roi), at the chosen pixel size.

    points : (N, 3) float ndarray — metres, z up; NaN rows are ignored.
    roi : (x_min, x_max, y_min, y_max) metres, or None for the bounding box of the points.

    >>> g = fit_grid(np.array([[0.0, 0.0, 0.0], [0.004, 0.002, 1.0]]), pixel_size=0.001, frame_size=32)
    >>> g.shape, g.origin_xy
    ((3, 5), (0.0, 0.0))
    """
    if roi is None:
        is_finite = finite_rows(points)
        if not is_finite.any():
            raise InputError("points must contain at least one finite point, got none")
        finite = points if is_finite.all() else points[is_finite]
        x_min, x_max = float(finite[:, 0].min()), float(finite[:, 0].max())
        y_min, y_max = float(finite[:, 1].min()), float(finite[:, 1].max())
    else:
        x_min, x_max, y_min, y_max = (float(v) for v in roi)
        if not (x_max > x_min and y_max > y_min):
            raise InputError(f"roi must be (x_min, x_max, y_min, y_max) with max > min, got {roi}")
    x_min, x_max, y_min, y_max = (float(v) for v in (x_min, x_max, y_min, y_max))
    size = choose_pixel_size((x_max - x_min, y_max - y_min), pixel_size=pixel_size, frame_size=frame_size, rule=rule)
    shape = (_cells_needed(y_max - y_min, size), _cells_needed(x_max - x_min, size))
    return Grid(origin_xy=(x_min, y_min), pixel_size=size, shape=shape)
