"""Bin tracking across the scans of one cell.

A robot cell's bin stays where it is for thousands of scans, while detecting it (detect_bin) costs 30-50 ms a
scan. So a detection is kept, with a signature of what the bin looks like from above where the parts inside
cannot change it: the heights of a band of cells just outside the interior outline (the rim, the wall tops
and the first few centimetres beyond them). Each new scan is projected onto that band only (a few ms); where
every side of the band still shows the same heights, the kept detection is the bin of this scan too. A bin
that moved (about 5 mm or more), was swapped, tilted, or has something over its rim fails the check on at
least one side and is detected again.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from binseg.projection.ortho import cloud_to_depth
from binseg.types import Grid

#: Cell of the signature's height band, metres.
TRACK_PIXEL = 0.004
#: Width of the band outside the interior outline, metres: a rim and the drop beyond it.
BAND_WIDTH = 0.03
#: The band is judged per angular sector around the interior's centroid: a turned bin moves each side
#: differently, and one moved side must not be outvoted by three unchanged ones.
NUM_SECTORS = 8
#: Sectors with fewer signature cells are not judged.
MIN_SECTOR_CELLS = 8
#: A signature needs this many judged sectors.
MIN_SECTORS = 4
#: Every sector needs at least this share of its signature cells measured again: a sensor drops points here
#: and there, but a band mostly unseen proves nothing (a gripper's shadow, a bin swapped for one whose walls
#: stand elsewhere), and the scan is detected afresh.
MIN_COMPARED = 0.5
#: Height differences are capped at this (metres), so that a cell's weight is bounded: a moved wall turns
#: each cell it uncovers into one capped difference, whatever lies beyond it.
DIFFERENCE_CAP = 0.03
#: The check compares each sector's band with the new scan's at no shift and shifted by up to SEARCH_CELLS
#: cells each way. A rim that moved outward by s uncovers a strip s wide of the band, which raises the mean
#: capped difference at no shift and lowers it at a shift towards the move; a rigid bin that moves, moves
#: outward somewhere. So the bin is where it was when, in every sector, no shift fits better than no shift
#: by more than MAX_GAIN (metres): sensor noise, and parts seen through a lattice wall, raise the difference
#: at every shift alike (tests/test_track.py and docs/LOCALIZATION.md give what this catches).
SEARCH_CELLS = 1
MAX_GAIN = 0.001
#: ... and the fit at no shift is within MAX_FIT (metres): else it is another bin, or another scene.
MAX_FIT = 0.012
#: A kept detection is replaced by a fresh one after this many scans even when it still matches, so that a
#: detection made while the bin was full (its floor hidden) does not outlive the fill.
MAX_TRACKED_SCANS = 30


@dataclass(frozen=True, eq=False)
class BinSignature:
    """The band of cells that identifies a detected bin.

    grid : the band's grid (TRACK_PIXEL cells over the interior outline + BAND_WIDTH).
    rows, cols : (K,) the band cells measured when the bin was detected.
    heights : (K,) float32 their highest z, metres.
    sectors : (K,) int sector of each cell (0..NUM_SECTORS-1).
    """

    grid: Grid
    rows: np.ndarray
    cols: np.ndarray
    heights: np.ndarray
    sectors: np.ndarray


@dataclass(frozen=True)
class TrackCheck:
    """How a scan compares with a signature: per judged sector, its mean capped height difference at no shift,
    how much better the best one-cell shift fits (both metres), and the share of its cells measured again;
    matches when every sector was seen again and shows the bin where it was (the constants above)."""

    matches: bool
    differences_m: tuple[float, ...]
    gains_m: tuple[float, ...]
    compared_share: tuple[float, ...]


def _band_grid(polygon_xy: np.ndarray, pixel: float, band: float) -> Grid:
    low = polygon_xy.min(axis=0) - band - pixel
    high = polygon_xy.max(axis=0) + band + pixel
    shape = (int(np.ceil((high[1] - low[1]) / pixel)) + 1, int(np.ceil((high[0] - low[0]) / pixel)) + 1)
    return Grid(origin_xy=(float(low[0]), float(low[1])), pixel_size=pixel, shape=shape)


def _band_cells(polygon_xy: np.ndarray, grid: Grid, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the cells outside the polygon within `band` of it, and their sectors."""
    shift = 4  # cv2.fillPoly's fixed-point bits: the outline is placed to 1/16 cell, not rounded to a cell
    corners = (polygon_xy - np.asarray(grid.origin_xy)) / grid.pixel_size
    inside = np.zeros(grid.shape, np.uint8)
    cv2.fillPoly(inside, [np.round(corners * (1 << shift)).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
    distance = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)  # cells to the nearest interior cell
    ring = (inside == 0) & (distance * grid.pixel_size <= band)
    cells = np.flatnonzero(ring)
    rows, cols = np.divmod(cells, grid.shape[1])
    centre = corners.mean(axis=0)
    angle = np.arctan2(rows - centre[1], cols - centre[0])
    sectors = np.floor((angle + np.pi) / (2 * np.pi) * NUM_SECTORS).astype(np.int64) % NUM_SECTORS
    return cells, sectors


def _judged(sectors: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.bincount(sectors, minlength=NUM_SECTORS) >= MIN_SECTOR_CELLS)


def bin_signature(points: np.ndarray, detection, *, pixel: float = TRACK_PIXEL,
                  band: float = BAND_WIDTH) -> BinSignature | None:
    """The signature of a detected bin in the scan it was detected in; None when too little of the band around
    its interior was measured to recognize it again (then every scan is detected).

    points : (N, 3) or (H, W, 3) metres, NaN rows allowed. detection : a BinDetection of kind "bin".
    """
    polygon = np.asarray(detection.inner_polygon_xy, dtype=np.float64)
    grid = _band_grid(polygon, pixel, band)
    cells, sectors = _band_cells(polygon, grid, band)
    heights = cloud_to_depth(np.asarray(points).reshape(-1, 3), grid).depth.ravel()[cells]
    measured = np.isfinite(heights)
    rows, cols = np.divmod(cells[measured], grid.shape[1])
    if len(_judged(sectors[measured])) < MIN_SECTORS:
        return None
    return BinSignature(grid=grid, rows=rows, cols=cols, heights=heights[measured].astype(np.float32),
                        sectors=sectors[measured])


def _sector_differences(signature: BinSignature, depth: np.ndarray, row_shift: int = 0, col_shift: int = 0):
    """(mean capped height difference (NUM_SECTORS,), number of cells compared (NUM_SECTORS,)) with the new
    scan's band sampled shifted by (row_shift, col_shift) cells."""
    rows, cols = signature.rows + row_shift, signature.cols + col_shift
    inside = (rows >= 0) & (rows < depth.shape[0]) & (cols >= 0) & (cols < depth.shape[1])
    heights = np.full(len(rows), np.nan, np.float32)
    heights[inside] = depth[rows[inside], cols[inside]]
    compared = np.isfinite(heights)
    difference = np.where(compared, np.minimum(np.abs(heights - signature.heights), DIFFERENCE_CAP), 0.0)
    counts = np.bincount(signature.sectors, weights=compared, minlength=NUM_SECTORS)
    sums = np.bincount(signature.sectors, weights=difference, minlength=NUM_SECTORS)
    return sums / np.maximum(counts, 1), counts


def check_signature(signature: BinSignature, points: np.ndarray) -> TrackCheck:
    """Does this scan show the bin of the signature where it was? (The constants above say how.)"""
    depth = cloud_to_depth(np.asarray(points).reshape(-1, 3), signature.grid).depth
    judged = _judged(signature.sectors)
    total = np.bincount(signature.sectors, minlength=NUM_SECTORS)
    differences, counts = _sector_differences(signature, depth)
    compared_share = counts[judged] / total[judged]
    differences = differences[judged]
    steps = range(-SEARCH_CELLS, SEARCH_CELLS + 1)
    best_shifted = np.min([_sector_differences(signature, depth, dr, dc)[0][judged]
                           for dr in steps for dc in steps if (dr, dc) != (0, 0)], axis=0)
    matches = bool(np.all(compared_share >= MIN_COMPARED) and np.all(differences - best_shifted <= MAX_GAIN)
                   and np.all(differences <= MAX_FIT))
    return TrackCheck(matches=matches, differences_m=tuple(round(float(d), 5) for d in differences),
                      gains_m=tuple(round(float(g), 5) for g in differences - best_shifted),
                      compared_share=tuple(round(float(c), 3) for c in compared_share))


class BinTracker:
    """Keeps the last detected bin of a cell and reuses it while scans still show it (see the module
    docstring). One tracker follows one cell; it is not thread-safe (use one per thread).

    detect : points -> BinDetection of kind "bin", or None (no bin in view); default locate_bin.
    max_tracked_scans : scans a detection is reused for before it is made afresh.
    """

    def __init__(self, detect=None, *, max_tracked_scans: int = MAX_TRACKED_SCANS):
        if detect is None:
            from binseg.localization.bin import locate_bin as detect
        self._detect = detect
        self.max_tracked_scans = int(max_tracked_scans)
        self._kept = None  # (detection, signature)
        self._tracked_scans = 0
        self.last_check: TrackCheck | None = None

    def reset(self) -> None:
        """Forget the kept bin (e.g. after the bin was changed on purpose): the next scan is detected."""
        self._kept, self._tracked_scans, self.last_check = None, 0, None

    def locate(self, points: np.ndarray):
        """(the bin of this scan or None, "tracked" | "detected")."""
        self.last_check = None
        if self._kept is not None and self._tracked_scans < self.max_tracked_scans:
            detection, signature = self._kept
            self.last_check = check_signature(signature, points)
            if self.last_check.matches:
                self._tracked_scans += 1
                return detection, "tracked"
        detection = self._detect(points)
        signature = bin_signature(points, detection) if detection is not None else None
        self._kept = (detection, signature) if signature is not None else None
        self._tracked_scans = 0
        return detection, "detected"
