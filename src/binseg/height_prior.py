"""The height prior: a second vote, beside the network's, for the cells that stand clear of the bin floor.

Inside a located bin, what rises over the visible floor and stays below the rim is almost always a
workpiece; the exceptions are the walls' lower parts, ribs and fillets, which lie outside the visible
floor's outline. The network misses some of what the prior finds: dense carpets of low parts (ring screws
8-12 mm high) and the tops of tall blocks (docs/MODEL.md, "Height prior"). A hard rule ("every such cell
is workpiece") also paints the dented and very tall walls that a detection's floor outline reaches; so the
prior adds a bias to the workpiece logit instead (pipeline.logits_to_frame_mask), which tips the cells the
network is unsure of and leaves those it is sure of. The bias is measured on validation scans
(`binseg calibrate`, meta "height_prior_bias"), like the decision margin.

HeightPrior (bias, min_height, noise_sigmas: what a checkpoint carries); height_prior_cells(region, grid,
filled) -> (rows, cols) bool or None."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from binseg._checks import InputError
from binseg.types import Grid

#: Metres above the floor a cell must stand, at least (the floor's own points lie within a few mm of it), for
#: a model calibrated before the threshold was (session 11's first calibration fixed it at the issue's 5 mm).
MIN_HEIGHT = 0.005
#: ... and at least this many times the scan's height noise (BinDetection.noise) on noisy sensors.
NOISE_SIGMAS = 4.0
#: Logits beyond this are no longer a vote: every prior cell would be workpiece.
MAX_BIAS = 100.0


@dataclass(frozen=True)
class HeightPrior:
    """The prior's vote: `bias` logits added to the workpiece logit of the cells that stand more than
    max(min_height, noise_sigmas x the scan's noise) above the located floor, below the rim, over the floor's
    outline. bias 0: off."""

    bias: float = 0.0
    min_height: float = MIN_HEIGHT
    noise_sigmas: float = NOISE_SIGMAS

    def __post_init__(self):
        for name, value, high in (("bias", self.bias, MAX_BIAS), ("min_height", self.min_height, 0.1),
                                  ("noise_sigmas", self.noise_sigmas, 20.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not (np.isfinite(value) and 0.0 <= value <= high):
                raise InputError(f"height prior {name} must be a number in 0..{high:g}, got {value!r}; "
                                 "calibrate the model again with `binseg calibrate --height-priors`")
            object.__setattr__(self, name, float(value))

    @classmethod
    def from_meta(cls, meta: dict, bias: float | None = None) -> "HeightPrior":
        """The prior a checkpoint's meta records (none: off); bias, if given, replaces its bias."""
        return cls(bias=meta.get("height_prior_bias", 0.0) if bias is None else bias,
                   min_height=meta.get("height_prior_min_height", MIN_HEIGHT),
                   noise_sigmas=meta.get("height_prior_noise_sigmas", NOISE_SIGMAS))

    def to_meta(self) -> dict:
        return {"height_prior_bias": self.bias, "height_prior_min_height": self.min_height,
                "height_prior_noise_sigmas": self.noise_sigmas}

    def cells(self, region, grid: Grid, filled: np.ndarray) -> np.ndarray | None:
        return height_prior_cells(region, grid, filled, min_height=self.min_height, noise_sigmas=self.noise_sigmas)


def height_prior_cells(region, grid: Grid, filled: np.ndarray, *, min_height: float = MIN_HEIGHT,
                       noise_sigmas: float = NOISE_SIGMAS) -> np.ndarray | None:
    """(rows, cols) bool: the grid cells whose centre lies over the region's visible floor outline (XY) and
    whose filled height is more than max(min_height, noise_sigmas x its noise) above its floor plane and
    below its rim. None when the region has no floor outline (None, or fewer than three vertices).

    region : a BinDetection or Cell (floor_polygon_xy, floor_plane, rim_z, floor_z; noise where known).
    filled : (rows, cols) hole-free heights of the grid, metres (world z).
    """
    polygon = None if region is None else getattr(region, "floor_polygon_xy", None)
    if polygon is None or len(polygon) < 3:
        return None
    filled = np.asarray(filled)
    threshold = max(min_height, noise_sigmas * float(getattr(region, "noise", 0.0) or 0.0))
    rim_height = float(region.rim_z) - float(region.floor_z)
    if not rim_height > threshold:  # a flat work surface (rim = floor): nothing stands inside a bin
        return np.zeros(filled.shape, bool)
    over_floor = floor_outline_cells(np.asarray(polygon, np.float64), grid)
    a, b, c, d = (float(v) for v in region.floor_plane)
    xs, ys = grid.cell_centres()
    with np.errstate(invalid="ignore"):
        height = a * xs[None, :] + b * ys[:, None] + c * filled + d
        return over_floor & (height > threshold) & (height < rim_height)


def floor_outline_cells(polygon_xy: np.ndarray, grid: Grid) -> np.ndarray:
    """(rows, cols) bool: the cells whose centre lies inside the (W, 2) polygon (metres, XY), even-odd rule.

    A scanline fill on the cell centres, exact where cv2.fillPoly is not (it also paints cells its outline
    touches, up to a few cells into thin spikes) and 0.5-0.8 ms against 12 ms for testing every centre at
    288 x 288 (matplotlib.path, not an inference dependency): each edge crossing a row's centre line toggles the cells left of it."""
    rows, cols = grid.shape
    polygon = np.asarray(polygon_xy, np.float64)
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    row_y = grid.origin_xy[1] + grid.pixel_size * np.arange(rows)
    row, edge = np.nonzero((y0[None] > row_y[:, None]) != (y1[None] > row_y[:, None]))
    crossing_x = x0[edge] + (row_y[row] - y0[edge]) * (x1[edge] - x0[edge]) / (y1[edge] - y0[edge])
    # The centres strictly left of a crossing have it on their right: the row's first `left` columns. Each
    # crossing toggles the parity at column 0 and back at `left`; a running XOR gives every cell's parity.
    left = np.clip(np.ceil((crossing_x - grid.origin_xy[0]) / grid.pixel_size), 0, cols).astype(np.intp)
    toggles = np.zeros((rows, cols + 1), np.uint8)
    np.bitwise_xor.at(toggles.reshape(-1), row * (cols + 1) + left, 1)
    toggles[:, 0] ^= (np.bincount(row, minlength=rows) & 1).astype(np.uint8)
    return np.bitwise_xor.accumulate(toggles[:, :cols], axis=1).astype(bool)
