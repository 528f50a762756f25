"""A grid along the bin: the scan turned about z so that its located bin lies along the grid's axes.

The projection grid is axis-aligned in the world's XY. A bin at 30 degrees to it has walls that are staircases of
cells and a bounding box up to 1.4 times its own, so the network sees it unlike the straight walls it sees of a
bin along the axes (the real scans turned by 30 degrees, the same detection turned with them: 95.93 -> 93.45 % on
phoxi_0; docs/MODEL.md, "Turned bins"). The labels belong to the points, so turning the points and the
region before projecting changes nothing but the picture the network gets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class GridTurn:
    """A turn by `yaw` radians about the world z axis (through the origin): world -> the grid's frame."""

    yaw: float

    @property
    def yaw_deg(self) -> float:
        return math.degrees(self.yaw)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64: grid-frame point = rotation @ world point."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points in the grid's frame, in their dtype (float32 stays float32); NaN rows stay NaN."""
        points = np.asarray(points)
        c, s = (np.asarray(v, dtype=points.dtype if points.dtype.kind == "f" else np.float64)
                for v in (math.cos(self.yaw), math.sin(self.yaw)))
        out = np.array(points, dtype=c.dtype, copy=True)
        out[..., 0] = c * points[..., 0] - s * points[..., 1]
        out[..., 1] = s * points[..., 0] + c * points[..., 1]
        return out

    def plane(self, plane) -> np.ndarray:
        """(a, b, c, d) of a world plane in the grid's frame: the normal turns, d stays (the turn's axis passes
        through the origin)."""
        plane = np.asarray(plane, dtype=np.float64)
        return np.concatenate([self.rotation @ plane[:3], plane[3:]])

    def region(self, region):
        """A bin interior (binseg.localization's BinDetection or Cell) in the grid's frame: its outlines and
        planes turned, its roi the turned interior outline's bounds with the region's own margin."""
        turn_xy = self.rotation[:2, :2].T
        old = np.asarray(region.inner_polygon_xy, dtype=np.float64)
        inner = old @ turn_xy
        low, high = inner.min(axis=0), inner.max(axis=0)
        x0, x1, y0, y1 = region.roi
        margin = max(old[:, 0].min() - x0, x1 - old[:, 0].max(), old[:, 1].min() - y0, y1 - old[:, 1].max(), 0.0)
        return replace(region, inner_polygon_xy=inner,
                       floor_polygon_xy=np.asarray(region.floor_polygon_xy, dtype=np.float64) @ turn_xy,
                       floor_plane=self.plane(region.floor_plane),
                       support_plane=None if region.support_plane is None else self.plane(region.support_plane),
                       roi=(float(low[0] - margin), float(high[0] + margin), float(low[1] - margin),
                            float(high[1] + margin)))


def bin_turn(region) -> GridTurn | None:
    """The smallest turn about z (within +-45 degrees) that lays the region's interior outline along the grid's
    axes: the turn of the outline's minimum-area rectangle (cv2.minAreaRect). None for no region, a flat work
    surface, or an outline already along the axes."""
    import cv2

    if region is None or getattr(region, "kind", "bin") != "bin" or getattr(region, "inner_polygon_xy", None) is None:
        return None
    outline = np.asarray(region.inner_polygon_xy, dtype=np.float32)
    if len(outline) < 3 or not np.isfinite(outline).all():
        return None
    angle = float(cv2.minAreaRect(outline)[2])
    # The rectangle's sides lie along the axes after a turn by -angle, or by any multiple of 90 degrees more.
    turn = -((angle + 45.0) % 90.0 - 45.0)
    return None if abs(turn) < 1e-6 else GridTurn(math.radians(turn))
