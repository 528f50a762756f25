"""The label editor's access to a dataset folder: list scans, build a scan's labelled depth map, save a
correction. Every path comes from a validated scan name and is checked to stay inside the dataset.

Saving writes, each atomically: label_map_auto.npz (once, the labels before any correction, kept beside
the corrected ones), label_map_manual.npz, cloud.npz with the corrected point labels, scan.json last
(label_source "manual", reviewed, label_revision + 1). A stale revision (a second tab) is refused.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.autolabel.files import LabelMapRecord, label_map_path, read_label_map, write_label_map
from binseg.io.layout import (Scan, cloud_path, list_scan_dirs, read_dataset_info, read_scan, scan_json_path,
                              scans_root, write_scan)
from binseg.types import BACKGROUND, IGNORE, Grid

SCAN_NAME = re.compile(r"\d{6}")


class ScanNotFound(LookupError):
    """A scan name that is malformed, unknown, or leads outside the dataset."""


class StaleRevision(RuntimeError):
    """The scan was saved elsewhere (another tab) since the page loaded it."""


@dataclass(frozen=True, eq=False)
class ScanView:
    """One scan as the editor shows it.

    cells : (rows, cols) uint8 label map on grid (row 0 = lowest y). depth : (rows, cols) float32 hole-filled
    heights, metres. point_cell : (N,) int64 flat cell of each point. map_source : "manual", "auto" or "labels".
    """

    name: str
    scan: Scan
    grid: Grid
    cells: np.ndarray
    depth: np.ndarray
    point_cell: np.ndarray
    map_source: str

    @property
    def revision(self) -> int:
        return int(self.scan.meta.get("label_revision", 0))

    @property
    def point_labels(self) -> np.ndarray:
        labels = self.scan.flat_labels
        return np.full(len(self.point_cell), BACKGROUND, np.uint8) if labels is None else labels


def _inside(root: Path, path: Path) -> Path:
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise ScanNotFound(f"{path} leads outside the dataset")
    return resolved


class DatasetStore:
    """A binseg dataset opened for correction (thread-safe: one save at a time per process)."""

    def __init__(self, dataset: Path):
        dataset = Path(dataset)
        if not dataset.is_dir():
            raise InputError(f"DIR must be a binseg dataset folder, got {dataset}, which is not a folder")
        self.info = read_dataset_info(dataset)
        self.root = dataset.resolve()
        if not list_scan_dirs(self.root):
            raise InputError(f"dataset {dataset} must hold at least one complete scan (scans/NNNNNN/scan.json), got none")
        self._lock = threading.Lock()

    # --- reading --------------------------------------------------------------------------------------

    def scan_names(self) -> list[str]:
        return [folder.name for folder in list_scan_dirs(self.root)]

    def folder(self, name: str) -> Path:
        if not isinstance(name, str) or not SCAN_NAME.fullmatch(name):
            raise ScanNotFound(f"scan name must be six digits, got {name!r:.40}")
        folder = _inside(self.root, scans_root(self.root) / name)
        if not scan_json_path(folder).is_file():
            raise ScanNotFound(f"scan {name} does not exist")
        for path in (cloud_path(folder), scan_json_path(folder)):
            _inside(self.root, path)
        return folder

    def summary(self) -> dict:
        import json

        scans = []
        for name in self.scan_names():
            try:
                meta = json.loads(scan_json_path(self.folder(name)).read_text())
            except (ScanNotFound, ValueError, OSError):
                continue
            scans.append({"name": name, "label_source": meta.get("label_source"),
                          "reviewed": bool(meta.get("reviewed", False))})
        return {"name": self.info.get("name", self.root.name), "scans": scans,
                "num_scans": len(scans), "num_reviewed": sum(s["reviewed"] for s in scans)}

    def _preprocess_grid(self, points: np.ndarray) -> Grid:
        from binseg.config import PreprocessConfig
        from binseg.projection import fit_grid

        record = dict(self.info.get("preprocess") or {})
        config = PreprocessConfig.from_json(record) if record else PreprocessConfig()
        return fit_grid(points, pixel_size=config.pixel_size, frame_size=config.frame_size,
                        rule=config.pixel_size_rule, roi=config.roi)

    def _fill_kernel(self) -> int:
        return int((self.info.get("preprocess") or {}).get("fill_kernel", 5))

    def view(self, name: str) -> ScanView:
        from binseg.filling import fill_holes
        from binseg.projection import cloud_to_depth, labels_to_cells

        folder = self.folder(name)
        scan = read_scan(folder, apply_roi=False)  # it rewrites the points: keep them all
        points = scan.flat_points
        record, map_source = None, "labels"
        for source in ("manual", "auto"):
            path = label_map_path(folder, source)
            if path.is_file():
                record, map_source = read_label_map(_inside(self.root, path)), source
                break
        grid = record.grid if record is not None else self._preprocess_grid(points)
        depth_map = cloud_to_depth(points, grid)
        if not (depth_map.point_cell >= 0).any():
            raise InputError(f"scan {name} has no point on its label map's grid")
        labels = scan.flat_labels
        if labels is None:
            labels = np.full(len(points), BACKGROUND, np.uint8)
        filled, cells = fill_holes(depth_map.depth, kernel=self._fill_kernel(),
                                   labels=labels_to_cells(labels, depth_map))
        if record is not None:
            cells = record.cells.astype(np.uint8)
        return ScanView(name=name, scan=scan, grid=grid, cells=cells, depth=filled,
                        point_cell=depth_map.point_cell, map_source=map_source)

    # --- writing --------------------------------------------------------------------------------------

    def save(self, name: str, *, revision: int, operations: list) -> ScanView:
        """Apply the page's edit log to the labels it was shown (at `revision`) and save everything."""
        from binseg.relabel.edits import apply_operations, operation_footprint, relabel_points

        with self._lock:
            view = self.view(name)
            if revision != view.revision:
                raise StaleRevision(f"scan {name} was saved elsewhere (revision {view.revision}, this page has "
                                    f"{revision}); reload it to see those labels")
            corrected = apply_operations(view.cells, operations)
            edited = operation_footprint(corrected.shape, operations) | (corrected != view.cells)
            point_labels = relabel_points(view.point_labels, view.point_cell, corrected, edited)
            folder = self.folder(name)
            auto_path = _inside(self.root, label_map_path(folder, "auto"))
            if not auto_path.exists():
                write_label_map(auto_path, LabelMapRecord(cells=view.cells, grid=view.grid,
                                                         point_labels=view.point_labels))
            write_label_map(_inside(self.root, label_map_path(folder, "manual")),
                            LabelMapRecord(cells=corrected, grid=view.grid, point_labels=point_labels))
            scan = view.scan
            meta = dict(scan.meta)
            if meta.get("label_source") != "manual":
                meta["label_source_before_manual"] = meta.get("label_source")
            meta.update({"label_source": "manual", "reviewed": True, "label_revision": view.revision + 1,
                         "manual_edits": int(meta.get("manual_edits", 0)) + len(operations)})
            shape = scan.points.shape[:-1]
            write_scan(self.root, int(name), Scan(points=scan.points, labels=point_labels.reshape(shape),
                                                  semantic=scan.semantic, instances=scan.instances, meta=meta))
            return self.view(name)


__all__ = ["DatasetStore", "ScanView", "ScanNotFound", "StaleRevision", "IGNORE"]
