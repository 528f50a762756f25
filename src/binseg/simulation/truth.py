"""Ground truth of the bin in a simulated scan (scan.json key "bin_truth"), for bin localization.

Bin (bin frame) + T_world_from_bin -> the record below; read_bin_truth(scan folder | scan.json | meta dict)
-> the same record with numpy arrays. All in the world frame of the scan's points (metres, z up):

    kind                    "bin" | "flat_surface" (no bin: parts on a table, pallet, floor or conveyor)
    floor_plane             [a, b, c, d], unit normal pointing up, a*x + b*y + c*z + d = 0: the bin's inner
                            floor surface (flat_surface: the work surface)
    inner_rim_polygon_xy    [[x, y], ...] inside outline of the opening at rim height, counter-clockwise
                            (flat_surface: the outline of the work surface's top)
    inner_floor_polygon_xy  [[x, y], ...] inside outline at floor level, counter-clockwise
    rim_z, floor_z          heights of the rim and of the inner floor at the bin centre, metres
    support_plane           [a, b, c, d] of the table / pallet / floor / conveyor top the bin stands on
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from binseg._checks import InputError

TRUTH_KEY = "bin_truth"
TRUTH_KINDS = ("bin", "flat_surface")


def horizontal_plane(z: float) -> list[float]:
    """[0, 0, 1, -z]: the horizontal plane at height z, normal up."""
    return [0.0, 0.0, 1.0, -float(z)]


def _plane_through(T_world_from_local: np.ndarray, z_local: float) -> list[float]:
    normal = T_world_from_local[:3, :3] @ np.array([0.0, 0.0, 1.0])
    point = T_world_from_local[:3, :3] @ np.array([0.0, 0.0, z_local]) + T_world_from_local[:3, 3]
    return [float(v) for v in normal] + [float(-normal @ point)]


def _polygon_to_world(polygon_xy: np.ndarray, z: float, T_world_from_bin: np.ndarray) -> list[list[float]]:
    points = np.column_stack([polygon_xy, np.full(len(polygon_xy), z)])
    world = points @ T_world_from_bin[:3, :3].T + T_world_from_bin[:3, 3]
    return np.round(world[:, :2], 7).tolist()


def bin_truth(bin, T_world_from_bin: np.ndarray, *, support_z: float) -> dict:
    """The "bin_truth" record of `bin` (bins.Bin, bin frame: inner floor at z = 0) placed by
    T_world_from_bin (4, 4), standing on a horizontal support whose top is at support_z (world, metres)."""
    half_x, half_y = bin.inner_size[0] / 2, bin.inner_size[1] / 2
    rectangle = np.array([[half_x, half_y], [-half_x, half_y], [-half_x, -half_y], [half_x, -half_y]])
    rim = rectangle if bin.rim_polygon_xy is None else np.asarray(bin.rim_polygon_xy)
    floor = rectangle if bin.floor_polygon_xy is None else np.asarray(bin.floor_polygon_xy)
    centre = T_world_from_bin[:3, 3]
    return {
        "kind": "bin",
        "floor_plane": _plane_through(T_world_from_bin, 0.0),
        "inner_rim_polygon_xy": _polygon_to_world(rim, bin.rim_z, T_world_from_bin),
        "inner_floor_polygon_xy": _polygon_to_world(floor, 0.0, T_world_from_bin),
        "rim_z": float(round(centre[2] + bin.rim_z, 9)),
        "floor_z": float(round(centre[2], 9)),
        "support_plane": horizontal_plane(support_z),
    }


def flat_surface_truth(outline_xy: np.ndarray, *, surface_z: float) -> dict:
    """The record of a scene without a bin: parts lie on the horizontal surface at surface_z whose top
    outline (K, 2) world XY (counter-clockwise) is given."""
    outline = np.round(np.asarray(outline_xy, dtype=np.float64), 7).tolist()
    return {"kind": "flat_surface", "floor_plane": horizontal_plane(surface_z), "inner_rim_polygon_xy": outline,
            "inner_floor_polygon_xy": outline, "rim_z": float(surface_z), "floor_z": float(surface_z),
            "support_plane": horizontal_plane(surface_z)}


def read_bin_truth(source) -> dict:
    """The bin ground truth of one simulated scan, with numpy arrays.

    source : a scan folder, its scan.json, a metadata dict (scan.meta) or a layout.Scan.
    Returns {"kind": str, "floor_plane": (4,) float64, "inner_rim_polygon_xy": (K, 2) float64,
    "inner_floor_polygon_xy": (K, 2) float64, "rim_z": float, "floor_z": float, "support_plane": (4,) float64},
    world frame of the scan's points, metres. Raises InputError when the scan has no bin truth (scans
    made before scene randomization, or real scans).

    Examples
    --------
    >>> truth = read_bin_truth({"bin_truth": flat_surface_truth([[1, 1], [-1, 1], [-1, -1], [1, -1]], surface_z=0.7)})
    >>> truth["kind"], truth["floor_plane"].tolist(), truth["inner_rim_polygon_xy"].shape
    ('flat_surface', [0.0, 0.0, 1.0, -0.7], (4, 2))
    """
    meta = source.meta if hasattr(source, "meta") else source
    if isinstance(meta, (str, Path)):
        path = Path(meta)
        path = path / "scan.json" if path.is_dir() else path
        if not path.is_file():
            raise FileNotFoundError(f"scan metadata not found: {path}")
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise InputError(f"{path} is not valid JSON ({error}); the scan is damaged")
    if not isinstance(meta, dict) or TRUTH_KEY not in meta:
        raise InputError(f"scan has no '{TRUTH_KEY}' record; simulate it again with this binseg version")
    record = meta[TRUTH_KEY]
    if record.get("kind") not in TRUTH_KINDS:
        raise InputError(f"bin_truth kind must be one of {', '.join(TRUTH_KINDS)}, got {record.get('kind')!r}")
    truth = {"kind": record["kind"], "rim_z": float(record["rim_z"]), "floor_z": float(record["floor_z"])}
    for key in ("floor_plane", "support_plane"):
        truth[key] = np.asarray(record[key], dtype=np.float64).reshape(4)
    for key in ("inner_rim_polygon_xy", "inner_floor_polygon_xy"):
        truth[key] = np.asarray(record[key], dtype=np.float64).reshape(-1, 2)
    return truth
