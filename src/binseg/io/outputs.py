"""What `binseg segment` (and `binseg demo`) writes for one scan: point files, labels, pictures and a report,
built in memory first so that nothing is written before all of it is ready, then written atomically.

Pictures are drawn as a person looking down into the bin sees them: +y up, so mask.png row 0 is the grid's
highest y (the last grid row)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.layout import SEGMENT_FILES


def mask_picture(cell_mask: np.ndarray) -> np.ndarray:
    """(rows, cols) bool grid mask -> (rows, cols) uint8 picture, 255 = workpiece, +y up (row 0 = highest y)."""
    return (np.asarray(cell_mask, dtype=np.uint8) * 255)[::-1].copy()


def segmentation_outputs(points: np.ndarray, result, *, input_name: str, model_info: dict,
                         timings_ms: dict) -> dict[str, bytes | dict | np.ndarray]:
    """File name -> content (bytes, JSON-ready dict or array) for one scan.

    points : (N, 3) or (H, W, 3) float32, metres, as segmented. result : its binseg.pipeline.Segmentation.
    """
    from binseg.io.clouds import ply_bytes
    from binseg.pictures import encode_png, for_display, overlay_labels
    from binseg.pipeline import split_cloud

    flat_labels = result.labels.reshape(-1)
    workpiece, background = split_cloud(np.asarray(points).reshape(-1, 3), flat_labels)
    grid = result.prepared.depth_map.grid
    report = {
        "input": input_name,
        "model": {k: model_info[k] for k in ("path", "arch", "decision_margin", "height_prior_bias",
                                             "height_prior_min_height", "height_prior_noise_sigmas", "refine_edges")
                  if k in model_info},
        "counts": {"points": int(flat_labels.size), "missing_points": result.num_missing,
                   "outside_grid_points": result.num_outside,
                   "workpiece_points": int(len(workpiece)), "background_points": int(len(background)),
                   "workpiece_cells": int(result.cell_mask.sum())},
        "labels_shape": list(result.labels.shape),
        "grid": grid.to_json(),
        # The grid (and mask.png, overlay.png) lie in the scan turned about the world z axis by this much, so that
        # the bin lies along the grid (pipeline.segment_cloud's align_grid); 0: the world's own X and Y.
        "grid_yaw_deg": 0.0 if result.turn is None else round(result.turn.yaw_deg, 4),
        "view": result.view,
        "framing": result.prepared.framing.to_json(),
        "empty_fraction": result.prepared.summary()["empty_fraction"],
        "timings_ms": timings_ms,
        "bin": None if result.region is None else _region_json(result.region, result.localization),
    }
    overlay = for_display(overlay_labels(result.prepared.filled, result.cell_mask))
    if result.region is not None:
        from binseg.localization import draw_detection

        overlay = draw_detection(overlay, grid, result.grid_region)
    return {
        SEGMENT_FILES["workpiece"]: ply_bytes(workpiece),
        SEGMENT_FILES["background"]: ply_bytes(background),
        SEGMENT_FILES["labels"]: result.labels.astype(np.uint8),
        SEGMENT_FILES["mask"]: encode_png(mask_picture(result.cell_mask)),
        SEGMENT_FILES["overlay"]: encode_png(overlay),
        SEGMENT_FILES["report"]: report,
    }


def _region_json(region, localization: str | None = None) -> dict:
    """The bin interior the labels were limited to, and where it came from: a cell file, a detection in this
    scan, or a detection of an earlier scan that this one was checked against ("tracked")."""
    from binseg.localization import Cell

    record = region.to_json()
    record["source"] = "cell" if isinstance(region, Cell) else "tracked" if localization == "tracked" else "detection"
    return record


def check_output_folder(out: Path) -> None:
    """--out must be a folder or not exist yet (it is created); a file of that name is refused."""
    out = Path(out)
    for folder in (out, *out.parents):
        if folder.exists():
            if not folder.is_dir():
                raise InputError(f"--out {out} must be a folder, but {folder} is a file; choose another --out")
            return


def write_outputs(out: Path, outputs: dict) -> None:
    """Write each file of outputs (as from segmentation_outputs) into out, atomically."""
    from binseg.io.atomic import atomic_write_bytes, atomic_write_json, atomic_write_npy

    check_output_folder(out)
    for name, value in outputs.items():
        if isinstance(value, dict):
            atomic_write_json(Path(out) / name, value)
        elif isinstance(value, np.ndarray):
            atomic_write_npy(Path(out) / name, value)
        else:
            atomic_write_bytes(Path(out) / name, value)
