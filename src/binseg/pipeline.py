"""The whole chain on arrays: cloud -> depth map (1) -> filled (2) -> frame (3) -> standardized (4) ->
network mask -> labels on the points (5).

Training and inference both call preprocess(), so they can never drift apart; `segment`, `evaluate`,
`demo` and the Python API (binseg.segment.Segmenter) all go from a cloud to labels through segment_cloud(),
with one decision rule (logits_to_frame_mask) and one frame -> cells -> points mapping
(frame_mask_to_cells, then projection.mask_to_labels)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.filling import fill_holes, remove_spikes
from binseg.framing import encode_heights, fit_frame, frame_channels
from binseg.height_prior import HeightPrior
from binseg.projection import cloud_to_depth, fit_grid, labels_to_cells, mask_to_labels
from binseg.projection.edges import refine_edge_labels
from binseg.projection.turn import GridTurn, bin_turn
from binseg.types import BACKGROUND, IGNORE, WORKPIECE, DepthMap, Framing, PointCloud


@dataclass(frozen=True, eq=False)
class Preprocessed:
    """What the network sees, and everything needed to bring its answer back to the points.

    depth_map : raw projection (holes NaN) with the point <-> cell correspondence.
    filled : (rows, cols) float32 hole-free heights, metres.
    framing : placement of the grid in the frame.
    network_input : (s, s) float32 encoded frame (standardized, or metric heights: config.height_input);
        padding = 0.
    is_grid : (s, s) bool, False on padding (ignored by the loss).
    network_channels : (C, s, s) float32, what the network is given (config.input_channels): network_input,
        then its local slope (framing.slope_channel) when asked; None only for a Preprocessed built by hand.
    cell_labels : (rows, cols) uint8 labels of the cells (winner's label, filled by vote) when the cloud
        had labels, else None. frame_labels : the same in the frame, IGNORE on padding.
    """

    depth_map: DepthMap
    filled: np.ndarray
    framing: Framing
    network_input: np.ndarray
    is_grid: np.ndarray
    height_reference: dict
    cell_labels: np.ndarray | None = None
    frame_labels: np.ndarray | None = None
    timings_ms: dict = field(default_factory=dict)
    #: True when the statistics covered the whole padded frame (PreprocessConfig.standardize_over "frame").
    is_padding_standardized: bool = False
    network_channels: np.ndarray | None = None

    @property
    def padding_value(self) -> float:
        """The network input's value on padding: 0, or the standardized height 0 (-mean / std)."""
        if not self.is_padding_standardized:
            return 0.0
        return -self.height_reference["offset_m"] / self.height_reference["scale_m"]

    @property
    def num_empty_cells(self) -> int:
        return int(self.depth_map.is_empty.sum())

    def summary(self) -> dict:
        grid = self.depth_map.grid
        projected = int((self.depth_map.point_cell >= 0).sum())
        return {
            "grid": grid.to_json(),
            "framing": self.framing.to_json(),
            "height_input": dict(self.height_reference,
                                 padding=(f"included as height 0, set to {self.padding_value:.4g}"
                                          if self.is_padding_standardized else "excluded, set to 0")),
            "num_points": int(len(self.depth_map.point_cell)),
            "num_points_projected": projected,
            "num_cells": grid.num_cells,
            "num_empty_cells": self.num_empty_cells,
            "num_filled_cells": self.num_empty_cells,
            "empty_fraction": self.num_empty_cells / grid.num_cells,
            "num_cells_cropped": grid.num_cells - int(self.is_grid.sum()),
        }


def preprocess(cloud: PointCloud, config: PreprocessConfig = PreprocessConfig(), *,
               floor_plane=None) -> Preprocessed:
    """Run stages 1-4 on a cloud (with its labels, if any, carried to cells and frame).

    floor_plane : (a, b, c, d) of the located bin floor (height above it = a x + b y + c z + d, world metres),
        for config.height_input "floor"; None there falls back to the map's support plane. Ignored otherwise.
    """
    if not isinstance(cloud, PointCloud):
        raise TypeError(f"cloud must be a PointCloud, got {type(cloud).__name__}; wrap it with PointCloud(points)")
    if cloud.num_points == 0:
        raise InputError("cloud must have at least one point, got an empty cloud")
    if not cloud.is_valid.any():
        raise InputError(f"cloud must have at least one finite point, got {cloud.num_points} NaN/inf points")
    timings = {}
    start = time.perf_counter()
    # Frames grow for a region of interest only (the located bin, a cell, --roi): a whole view framed at coarse
    # pixels (no bin found) scored lower grown than at the base frame (docs/MODEL.md, "Frame growth").
    max_pixel_size, max_frame_size = (config.max_pixel_size, config.max_frame_size) if config.roi is not None \
        else (None, None)
    grid = fit_grid(cloud.points, pixel_size=config.pixel_size, frame_size=config.frame_size,
                    rule=config.pixel_size_rule, roi=config.roi, finite=cloud.is_valid,
                    max_pixel_size=max_pixel_size, max_frame_size=max_frame_size)
    depth_map = cloud_to_depth(cloud.points, grid)
    timings["project"] = (time.perf_counter() - start) * 1e3

    start = time.perf_counter()
    cell_labels = None if cloud.labels is None else labels_to_cells(cloud.labels, depth_map)
    depth = depth_map.depth if config.spike_height is None else remove_spikes(depth_map.depth, height=config.spike_height)
    filled, cell_labels = fill_holes(depth, kernel=config.fill_kernel, labels=cell_labels)
    timings["fill"] = (time.perf_counter() - start) * 1e3

    start = time.perf_counter()
    framing = fit_frame(grid.shape, config.frame_size, max_frame_size)
    is_grid = framing.grid_in_frame()
    is_padding_standardized = config.standardize_over == "frame"
    floor = None
    if config.height_input == "floor" and floor_plane is not None:
        floor = framing.to_frame(floor_heights(grid, floor_plane), fill_value=0)
    network_input, reference = encode_heights(framing.to_frame(filled, fill_value=0), is_grid,
                                              config.height_input, pixel_size=grid.pixel_size,
                                              include_padding=is_padding_standardized, floor=floor)
    if floor is not None:
        reference["floor_plane"] = [float(v) for v in floor_plane]
    channels = frame_channels(network_input, is_grid, config.input_channels, metres_per_unit=reference["scale_m"],
                              pixel_size=grid.pixel_size)
    frame_labels = None if cell_labels is None else framing.to_frame(cell_labels, fill_value=IGNORE)
    timings["frame"] = (time.perf_counter() - start) * 1e3
    return Preprocessed(depth_map=depth_map, filled=filled, framing=framing, network_input=network_input,
                        is_grid=is_grid, height_reference=reference, cell_labels=cell_labels,
                        frame_labels=frame_labels, timings_ms=timings,
                        is_padding_standardized=is_padding_standardized, network_channels=channels)


def floor_heights(grid, floor_plane) -> np.ndarray:
    """(rows, cols) float32 height z of the plane a x + b y + c z + d = 0 at each cell centre of the grid."""
    a, b, c, d = (float(v) for v in floor_plane)
    if not abs(c) > 1e-6:
        raise InputError(f"floor plane {list(floor_plane)} is vertical; a bin floor must face up")
    xs, ys = grid.cell_centres()
    return (-(a * xs[None, :] + b * ys[:, None] + d) / c).astype(np.float32)


def logits_to_frame_mask(logits: np.ndarray, margin: float = 0.0, *, bias: np.ndarray | None = None) -> np.ndarray:
    """The decision rule: (..., 2, s, s) logits -> (..., s, s) bool, workpiece where its logit is larger than
    the background's by strictly more than `margin`; bias (s, s), if given, is added to the workpiece logit
    first (the height prior's vote, binseg.height_prior).

    margin 0 is argmax (a tie goes to background, as argmax's first maximum does), which training reports its
    validation IoU with, and the conservative one for a robot (a pixel the network cannot decide on is not
    picked). A model trained with the loss averaged over classes overrates the rare class: its checkpoint
    carries the margin measured on validation scans (meta "decision_margin", `binseg calibrate`).

    >>> logits_to_frame_mask(np.array([[[0.0, 1.0, 2.0]], [[0.0, 2.0, 1.0]]])).tolist()
    [[False, True, False]]
    >>> logits_to_frame_mask(np.array([[[0.0, 0.0, 0.0]], [[0.5, 2.0, -1.0]]]), margin=1.0).tolist()
    [[False, True, False]]
    >>> logits_to_frame_mask(np.array([[[0.0, 0.0, 0.0]], [[0.5, 2.0, -1.0]]]), margin=1.0,
    ...                      bias=np.array([[1.0, 0.0, 1.0]])).tolist()
    [[True, True, False]]
    """
    logits = np.asarray(logits)
    if bias is not None:
        return logits[..., WORKPIECE, :, :] - logits[..., BACKGROUND, :, :] + bias > margin
    if margin == 0.0:
        return logits[..., WORKPIECE, :, :] > logits[..., BACKGROUND, :, :]
    return logits[..., WORKPIECE, :, :] - logits[..., BACKGROUND, :, :] > margin


def frame_height_prior(prepared: Preprocessed, region, prior: HeightPrior = HeightPrior()) -> np.ndarray | None:
    """(s, s) bool frame of the height prior's cells (binseg.height_prior), False on padding; None without a
    region or where it has no floor outline."""
    cells = prior.cells(region, prepared.depth_map.grid, prepared.filled)
    return None if cells is None else prepared.framing.to_frame(cells, fill_value=False)


def frame_mask_to_cells(frame_mask: np.ndarray, prepared: Preprocessed) -> np.ndarray:
    """(s, s) bool/uint8 frame mask -> (rows, cols) bool mask on the projection grid; cells cropped out
    of the frame are background."""
    frame_mask = np.asarray(frame_mask)
    rows, cols = prepared.framing.frame_shape
    if frame_mask.shape != (rows, cols):
        raise InputError(f"mask shape {frame_mask.shape} does not match the frame {rows}x{cols}")
    return prepared.framing.from_frame(frame_mask.astype(bool), fill_value=False)


def frame_mask_to_labels(frame_mask: np.ndarray, prepared: Preprocessed) -> np.ndarray:
    """Stage 5: (s, s) bool/uint8 mask in the frame -> (N,) uint8 point labels in input order.

    Cells cropped out of the frame, points outside the grid and missing points get BACKGROUND.
    """
    return mask_to_labels(frame_mask_to_cells(frame_mask, prepared), prepared.depth_map)


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The answer for one cloud.

    labels : (N,) uint8 BACKGROUND / WORKPIECE, one per input point in input order; missing points (NaN) and
        points outside the grid are BACKGROUND.
    frame_mask : (s, s) bool workpiece mask in the network frame (what the pixel metrics compare).
    cell_mask : (rows, cols) bool workpiece mask on the projection grid.
    prepared : the network input and the grid <-> point correspondence.
    num_missing : points without three finite coordinates. num_outside : finite points outside the grid
        (stray points beyond the cloud's robust extent, or outside the roi).
    timings_ms : per-stage wall times (project, fill, frame, network, prior (the height prior and the decision),
        back_map).
    region : the bin interior the labels were limited to (a binseg.localization Cell or BinDetection), or None.
    view : what the grid covers: "whole view" (the robust extent of the points), "roi", "bin" (the region's
        roi), or the located bin's surroundings when the whole view did not fit the frame (binseg.segment).
    frame_logits : (2, s, s) float32 logits of the frame (binseg.evaluation.calibrate sweeps margins on them).
    frame_prior : (s, s) bool, the height prior's cells in the frame (binseg.height_prior), whose workpiece
        logit got its bias; None without a region or with the prior off.
    localization : how binseg.segment found the bin of this scan: "detected", "tracked" (the bin of an earlier
        scan, verified in this one: binseg.localization.track), or None (not localized).
    turn : the turn about z that put the bin along the grid's axes (binseg.projection.turn.GridTurn), or None: the
        grid, cell_mask, frame_mask and prepared are then in the turned frame (grid point = turn.points(world
        point)); region and labels are not.
    """

    labels: np.ndarray
    frame_mask: np.ndarray
    cell_mask: np.ndarray
    prepared: Preprocessed
    num_missing: int = 0
    num_outside: int = 0
    timings_ms: dict = field(default_factory=dict)
    region: object | None = None
    view: str = "whole view"
    frame_logits: np.ndarray | None = None
    localization: str | None = None
    frame_prior: np.ndarray | None = None
    turn: GridTurn | None = None

    @property
    def num_workpiece(self) -> int:
        return int((self.labels == WORKPIECE).sum())

    def grid_points(self, points: np.ndarray) -> np.ndarray:
        """World points in the grid's frame (turned when turn is set), to go with prepared and grid_region."""
        return points if self.turn is None else self.turn.points(points)

    @property
    def grid_region(self):
        """The region in the grid's frame (turned with the scan when turn is set), as drawn on the grid."""
        return self.region if self.turn is None or self.region is None else self.turn.region(self.region)

    def region_labels(self, frame_mask: np.ndarray, points: np.ndarray, *,
                      refine_edges: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """frame_mask_to_region_labels of another frame mask of this scan (its world points given), as
        segment_cloud took its own: in the grid's frame, the interior cut in the world's."""
        world = None if self.turn is None or self.region is None else (self.region, points)
        return frame_mask_to_region_labels(frame_mask, self.prepared, self.grid_region, self.grid_points(points),
                                           refine_edges=refine_edges, world=world)


def segment_cloud(cloud: PointCloud, predict_logits: Callable[[np.ndarray], np.ndarray],
                  config: PreprocessConfig = PreprocessConfig(), *, region=None, floor_plane=None,
                  decision_margin: float = 0.0, refine_edges: bool = True,
                  height_prior: HeightPrior = HeightPrior(), align_grid: bool = True) -> Segmentation:
    """Cloud -> labels on its points: the one inference path.

    predict_logits : (B, C, s, s) float32 network inputs -> (B, 2, s, s) logits (a torch model through
        binseg.network.predict.predict_logits, or an onnxruntime session); binseg.segment.Segmenter holds one.
    config : the model's preprocessing (PreprocessConfig saved in its checkpoint).
    region : a bin interior (anything with .roi and .interior_mask(points), e.g. binseg.localization's Cell or
        BinDetection). The grid covers its roi (unless config has a roi of its own) and every point and cell
        outside the interior is background: walls, rim and whatever stands around the bin. Its floor_plane is
        the floor of the "floor" height input.
    floor_plane : the bin floor for the "floor" height input when no region is given (see preprocess).
    decision_margin : how much larger the workpiece logit must be (logits_to_frame_mask).
    refine_edges : the points of cells on the mask's edges take the label of the neighbouring cells nearest
        them in height and place (projection.edges); False: every point its cell's label, as in the paper.
    height_prior : its bias is added to the workpiece logit of the region's height-prior cells
        (binseg.height_prior.HeightPrior; bias 0: off).
    align_grid : with a region framed on its own roi, turn the cloud and the region about z so that the bin lies
        along the grid's axes first (binseg.projection.turn): the labels are the same points', the picture the
        network gets is of a bin along its axes.
    """
    view = "whole view" if config.roi is None else "roi"
    world_region, turn, turn_ms, world = region, None, {}, None
    if region is not None and config.roi is None:
        turn = bin_turn(region) if align_grid else None
        if turn is not None:
            start = time.perf_counter()
            world = (region, cloud.points)
            cloud = PointCloud(turn.points(cloud.points), organized_shape=cloud.organized_shape, labels=cloud.labels)
            region = turn.region(region)
            turn_ms = {"turn": (time.perf_counter() - start) * 1e3}
        config = replace(config, roi=tuple(float(v) for v in region.roi))
        view = "bin"
    if floor_plane is None and region is not None:
        floor_plane = getattr(region, "floor_plane", None)
    prepared = preprocess(cloud, config, floor_plane=floor_plane)
    start = time.perf_counter()
    logits = np.asarray(predict_logits(prepared.network_channels[None]))
    rows, cols = prepared.framing.frame_shape
    if logits.shape != (1, 2, rows, cols):
        raise InputError(f"the model must return logits of shape (1, 2, {rows}, {cols}), got {logits.shape}")
    middle = time.perf_counter()
    # Found only where it votes: a model without a prior pays nothing (calibration finds the cells itself).
    frame_prior = frame_height_prior(prepared, region, height_prior) if region is not None and height_prior.bias \
        else None
    bias = None if frame_prior is None else height_prior.bias * frame_prior
    frame_mask = logits_to_frame_mask(logits[0], decision_margin, bias=bias)
    decided = time.perf_counter()
    frame_mask, cell_mask, labels = frame_mask_to_region_labels(frame_mask, prepared, region, cloud.points,
                                                                refine_edges=refine_edges, world=world)
    end = time.perf_counter()
    timings = dict(turn_ms, **prepared.timings_ms, network=(middle - start) * 1e3, prior=(decided - middle) * 1e3,
                   back_map=(end - decided) * 1e3)
    num_missing = cloud.num_points - int(np.count_nonzero(cloud.is_valid))
    num_outside = int(np.count_nonzero(prepared.depth_map.point_cell < 0)) - num_missing
    return Segmentation(labels=labels, frame_mask=frame_mask, cell_mask=cell_mask, prepared=prepared,
                        num_missing=num_missing, num_outside=num_outside, timings_ms=timings, region=world_region,
                        view=view, frame_logits=logits[0], frame_prior=frame_prior, turn=turn)


def frame_mask_to_region_labels(frame_mask: np.ndarray, prepared: Preprocessed, region, points: np.ndarray, *,
                                refine_edges: bool = False, world=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame mask, cell mask, (N,) point labels) of a frame mask, limited to a region's interior (None: no
    limit): cells and points outside it are background. refine_edges: see segment_cloud.
    world : (region, points) in the world's frame when region and points are turned along the bin
        (Segmentation.turn): the points' own interior test is the world region's, so that no point outside the
        interior a user is given (report.json's bin) is workpiece, whatever the turned outline's raster says."""
    cell_mask = frame_mask_to_cells(frame_mask, prepared)
    if region is not None:
        cell_mask = _keep_inside(region, cell_mask, prepared)
        frame_mask = prepared.framing.to_frame(cell_mask, fill_value=False)
    labels = mask_to_labels(cell_mask, prepared.depth_map)
    if refine_edges:
        labels = refine_edge_labels(labels, cell_mask, prepared.depth_map, prepared.filled, points,
                                    decided=prepared.framing.cells_in_frame())
    if region is not None:
        # Only workpiece points can change, so only they are tested (a tenth of the points, typically).
        region, points = (region, points) if world is None else world
        candidates = np.flatnonzero(labels == WORKPIECE)
        labels[candidates[~region.interior_mask(points[candidates])]] = BACKGROUND
    return frame_mask, cell_mask, labels


def _keep_inside(region, cell_mask: np.ndarray, prepared: Preprocessed) -> np.ndarray:
    """The workpiece cells whose centre, at its filled height, lies inside the region's interior."""
    rows, cols = np.nonzero(cell_mask)
    xs, ys = prepared.depth_map.grid.cell_centres()
    centres = np.column_stack([xs[cols], ys[rows], prepared.filled[rows, cols]])
    kept = np.zeros_like(cell_mask)
    kept[rows, cols] = region.interior_mask(centres)
    return kept


def split_cloud(points: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(workpiece points, background points) of the finite points; labels (N,) uint8."""
    finite = np.isfinite(points).all(axis=1)
    is_workpiece = labels == 1
    return points[finite & is_workpiece], points[finite & ~is_workpiece]
