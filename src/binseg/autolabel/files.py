"""Files that auto-labelling and the label editor add to the dataset layout of binseg.io.layout.

    <dataset>/empty_bins/<bin_id>/cloud.npz     points (M, 3) float32: the merged empty-bin reference
    <dataset>/scans/NNNNNN/label_map_auto.npz   the automatic labelled depth map (kept when corrected)
    <dataset>/scans/NNNNNN/label_map_manual.npz the corrected labelled depth map (label editor)

A label map holds cells (rows, cols) uint8 (row 0 = lowest y, BACKGROUND / WORKPIECE / IGNORE), the grid
(origin_xy, pixel_size in metres, shape) and point_labels (N,) uint8 in the scan's point order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.atomic import atomic_write_npz
from binseg.io.npz import read_npz
from binseg.io.layout import LABEL_MAP_SOURCES, empty_bin_cloud_path, label_map_path  # noqa: F401 (re-exported)
from binseg.types import Grid

@dataclass(frozen=True, eq=False)
class LabelMapRecord:
    """cells (rows, cols) uint8 on grid; point_labels (N,) uint8; raw_cells (rows, cols) uint8 or None
    (the map before closing, auto maps only)."""

    cells: np.ndarray
    grid: Grid
    point_labels: np.ndarray
    raw_cells: np.ndarray | None = None


def write_label_map(path: Path, record: LabelMapRecord) -> Path:
    arrays = {"cells": record.cells.astype(np.uint8), "point_labels": record.point_labels.astype(np.uint8),
              "grid_origin_xy": np.asarray(record.grid.origin_xy, np.float64),
              "grid_pixel_size": np.asarray(record.grid.pixel_size, np.float64),
              "grid_shape": np.asarray(record.grid.shape, np.int64)}
    if record.raw_cells is not None:
        arrays["raw_cells"] = record.raw_cells.astype(np.uint8)
    return atomic_write_npz(path, **arrays)


def read_label_map(path: Path) -> LabelMapRecord:
    path = Path(path)
    arrays = read_npz(path, what="label map", hint="delete it and run autolabel (or the label editor) again")
    try:
        grid = Grid(origin_xy=tuple(arrays["grid_origin_xy"].tolist()),
                    pixel_size=float(arrays["grid_pixel_size"]), shape=tuple(arrays["grid_shape"].tolist()))
        record = LabelMapRecord(cells=arrays["cells"], grid=grid, point_labels=arrays["point_labels"],
                                raw_cells=arrays.get("raw_cells"))
    except (OSError, ValueError, KeyError, EOFError) as error:
        raise InputError(f"label map {path} is damaged or not a label map ({error}); delete it and run "
                         "autolabel (or the label editor) again") from None
    if record.cells.shape != grid.shape:
        raise InputError(f"label map {path} must hold cells of its grid shape {grid.shape}, got {record.cells.shape}")
    return record
