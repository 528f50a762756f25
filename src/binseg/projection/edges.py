"""Stage 5, at the edges of the mask: the points of a cell on the border between workpiece and background
take the label of the cell they match, not of the cell they fell in.

A cell holds every point that falls in it, and its label is that of its highest point (the one the network
saw). Where a part's edge crosses a cell, the floor points beside the part share the part's cell and would
all be called workpiece (or the part's rim points, in a floor cell, background). Each such point is given
the label of the neighbouring cells weighted by how near they lie and how close their height is to the
point's own: a joint bilateral upsampling of the mask (Kopf et al., "Joint bilateral upsampling", 2007),
guided by height. Only cells whose 3 x 3 neighbourhood holds both labels are touched; elsewhere every point
keeps its cell's label, as the paper's stage 5 gives it.
"""

from __future__ import annotations

import cv2
import numpy as np

from binseg.types import BACKGROUND, WORKPIECE, DepthMap

#: The height difference (metres) and the distance in the XY plane (cells) over which a neighbouring cell's
#: weight falls to exp(-1/2): a part's edge is a step of a few millimetres at least, a cell's neighbours
#: lie one cell away. Chosen on the simulated test sets (docs/MODEL.md, "Edge points"), not on real scans.
EDGE_HEIGHT_SCALE = 0.003
EDGE_DISTANCE_SCALE = 1.5

_NEIGHBOURS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1))


def edge_cells(cell_mask: np.ndarray, decided: np.ndarray | None = None) -> np.ndarray:
    """(rows, cols) bool: decided cells whose 3 x 3 neighbourhood holds both workpiece and background among
    the decided cells (decided: None = all; cells beyond the grid count as neither)."""
    mask = np.asarray(cell_mask, dtype=bool)
    decided = np.ones(mask.shape, dtype=bool) if decided is None else np.asarray(decided, dtype=bool)
    square = np.ones((3, 3), np.uint8)

    def near(cells):
        return cv2.dilate(cells.view(np.uint8), square, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0

    return decided & near(mask & decided) & near(~mask & decided)


def refine_edge_labels(labels: np.ndarray, cell_mask: np.ndarray, depth_map: DepthMap, heights: np.ndarray,
                       points: np.ndarray, *, decided: np.ndarray | None = None,
                       height_scale: float = EDGE_HEIGHT_SCALE,
                       distance_scale: float = EDGE_DISTANCE_SCALE) -> np.ndarray:
    """Point labels with the points of edge cells relabelled by their neighbourhood.

    labels : (N,) uint8 point labels as mask_to_labels gives them (each point its cell's label).
    cell_mask : (rows, cols) bool workpiece mask on depth_map.grid.
    heights : (rows, cols) float hole-free cell heights (the highest point of each cell, holes filled).
    points : (N, 3) the cloud the depth map was projected from.
    decided : (rows, cols) bool, the cells the network labelled (None: all). The others (cropped out of the
        frame) keep their points' labels and lend no weight.
    Returns a new (N,) uint8 array: a point of an edge cell is WORKPIECE where the weighted share of workpiece
    among the 3 x 3 cells around it exceeds one half (weights exp(-d_xy^2 / 2 (distance_scale pixel)^2 -
    dz^2 / 2 height_scale^2), d from the point to each cell's centre and height); other points keep theirs.
    """
    grid = depth_map.grid
    mask = np.asarray(cell_mask, dtype=bool)
    decided = np.ones(mask.shape, dtype=bool) if decided is None else np.asarray(decided, dtype=bool)
    edges = edge_cells(mask, decided)
    # One gather over the points: the cell -1 of a point not projected picks the False appended.
    chosen = np.flatnonzero(np.append(edges.ravel(), False)[depth_map.point_cell])
    refined = np.array(labels, dtype=np.uint8, copy=True)
    if not len(chosen):
        return refined
    # Heights padded by one cell all round, undecided and outside cells infinitely far in height (no weight):
    # each neighbour is one flat offset from the point's own padded cell.
    cols_padded = grid.shape[1] + 2
    padded_height = np.full((grid.shape[0] + 2, cols_padded), np.inf, np.float32)
    padded_height[1:-1, 1:-1] = np.where(decided, heights, np.inf)
    padded_mask = np.zeros(padded_height.shape, dtype=bool)
    padded_mask[1:-1, 1:-1] = mask
    padded_height, padded_mask = padded_height.ravel(), padded_mask.ravel()
    rows, cols = np.divmod(depth_map.point_cell[chosen], grid.shape[1])
    own = (rows + 1) * cols_padded + cols + 1
    flat = np.asarray(points).reshape(-1, 3)[chosen]
    # Offsets from the own cell's centre, in cells (the distance terms separate into x and y).
    x_cell, y_cell = grid.cell_centres()
    dx = (flat[:, 0] - x_cell[cols].astype(np.float32)) / grid.pixel_size
    dy = (flat[:, 1] - y_cell[rows].astype(np.float32)) / grid.pixel_size
    z = flat[:, 2].astype(np.float32)
    xy_term = np.float32(1.0 / (2.0 * distance_scale ** 2))
    z_term = np.float32(1.0 / (2.0 * height_scale ** 2))
    x_part = [(dx - step) ** 2 * xy_term for step in (-1, 0, 1)]
    y_part = [(dy - step) ** 2 * xy_term for step in (-1, 0, 1)]
    exponents = np.empty((len(_NEIGHBOURS), len(chosen)), np.float32)
    is_workpiece = np.empty((len(_NEIGHBOURS), len(chosen)), dtype=bool)
    for k, (dr, dc) in enumerate(_NEIGHBOURS):
        neighbour = own + (dr * cols_padded + dc)
        with np.errstate(invalid="ignore", over="ignore"):
            exponents[k] = x_part[dc + 1] + y_part[dr + 1] + (z - padded_height[neighbour]) ** 2 * z_term
        is_workpiece[k] = padded_mask[neighbour]
    # Shifted by each point's smallest exponent (its own cell is always decided and finite), so a point far
    # in height from all its neighbours (a flying pixel) still follows the nearest of them rather than
    # underflowing to no weight at all.
    weight = np.exp(-(exponents - exponents.min(axis=0)))
    share = (weight * is_workpiece).sum(axis=0) / weight.sum(axis=0)
    refined[chosen] = np.where(share > 0.5, WORKPIECE, BACKGROUND)
    return refined
