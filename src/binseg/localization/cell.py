"""A work cell's measured bin: interior outline, floor plane and roi, measured once from empty-bin scans
(`binseg cell`) and read by the commands that take scans. JSON on disk, written atomically, every field
checked on read."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError

CELL_VERSION = 1
MAX_POLYGON_VERTICES = 10_000


@dataclass(frozen=True, eq=False)
class Cell:
    """A measured bin interior (see BinDetection for the geometry fields), with its provenance.

    sources : the scan files it was measured from. num_points : points merged from them.
    noise : the height noise of the empty-bin scans (BinDetection.noise), metres; the height prior's threshold
        scales with it (binseg.height_prior). 0 for cell files written before it was recorded.
    """

    kind: str
    floor_plane: np.ndarray
    support_plane: np.ndarray | None
    inner_polygon_xy: np.ndarray
    floor_polygon_xy: np.ndarray
    rim_z: float
    floor_z: float
    roi: tuple[float, float, float, float]
    sources: tuple[str, ...] = ()
    num_points: int = 0
    confidence: float = 0.0
    version: int = CELL_VERSION
    noise: float = 0.0

    @classmethod
    def from_detection(cls, detection, *, sources=(), num_points: int = 0) -> "Cell":
        return cls(kind=detection.kind, floor_plane=detection.floor_plane, support_plane=detection.support_plane,
                   inner_polygon_xy=detection.inner_polygon_xy, floor_polygon_xy=detection.floor_polygon_xy,
                   rim_z=detection.rim_z, floor_z=detection.floor_z, roi=detection.roi,
                   sources=tuple(str(s) for s in sources), num_points=int(num_points),
                   confidence=float(detection.confidence), noise=float(getattr(detection, "noise", 0.0)))

    def interior_mask(self, points: np.ndarray, *, tolerance: float = 0.005) -> np.ndarray:
        """(...) bool per point of a (..., 3) array: inside the interior and above the floor - tolerance."""
        from binseg.localization.bin import interior_mask

        return interior_mask(points, self.inner_polygon_xy, self.floor_plane, tolerance=tolerance)

    def to_json(self) -> dict:
        return {
            "version": self.version, "kind": self.kind,
            "floor_plane": [float(v) for v in self.floor_plane],
            "support_plane": None if self.support_plane is None else [float(v) for v in self.support_plane],
            "inner_polygon_xy": np.asarray(self.inner_polygon_xy, dtype=float).round(6).tolist(),
            "floor_polygon_xy": np.asarray(self.floor_polygon_xy, dtype=float).round(6).tolist(),
            "rim_z": float(self.rim_z), "floor_z": float(self.floor_z), "roi": [float(v) for v in self.roi],
            "sources": list(self.sources), "num_points": self.num_points, "confidence": float(self.confidence),
            "noise": float(self.noise),
        }

    @classmethod
    def from_json(cls, record, *, source: str = "cell") -> "Cell":
        if not isinstance(record, dict):
            raise InputError(f"{source} must hold a JSON object, got {type(record).__name__}")
        version = record.get("version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise InputError(f"{source}: version must be an integer, got {version!r}")
        if version > CELL_VERSION:
            raise InputError(f"{source} is cell format {version}, newer than this binseg reads ({CELL_VERSION}); "
                             "upgrade binseg or measure the cell again")
        fields = check_geometry_record(record, source=source)
        sources = record.get("sources", [])
        if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
            raise InputError(f"{source}: sources must be a list of file names, got {sources!r}")
        num_points = _number(record, "num_points", source, integer=True, default=0)
        confidence = _number(record, "confidence", source, default=0.0)
        noise = _number(record, "noise", source, default=0.0)
        if not 0.0 <= noise < 1.0:
            raise InputError(f"{source}: noise must be a number of metres in 0..1, got {noise!r}")
        return cls(**fields, sources=tuple(sources), num_points=int(num_points), confidence=float(confidence),
                   version=version, noise=float(noise))


def _number(record: dict, key: str, source: str, *, integer: bool = False, default=None) -> float:
    value = record.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or (
            integer and int(value) != value):
        kind = "an integer" if integer else "a finite number"
        raise InputError(f"{source}: {key} must be {kind}, got {value!r}")
    return value


def _plane(value, key: str, source: str) -> np.ndarray:
    array = np.asarray(value, dtype=object)
    if array.shape != (4,) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in array):
        raise InputError(f"{source}: {key} must be 4 numbers (a, b, c, d), got {value!r}")
    plane = array.astype(np.float64)
    norm = np.linalg.norm(plane[:3])
    if not np.isfinite(plane).all() or abs(norm - 1.0) > 1e-3 or plane[2] < 0.5:
        raise InputError(f"{source}: {key} must have a unit normal within 60 degrees of +z, got {value!r}")
    return plane


def _polygon(value, key: str, source: str) -> np.ndarray:
    if not isinstance(value, list) or not 3 <= len(value) <= MAX_POLYGON_VERTICES:
        got = f"{len(value)} vertices" if isinstance(value, list) else repr(value)[:60]
        raise InputError(f"{source}: {key} must be a list of 3 to {MAX_POLYGON_VERTICES} [x, y] vertices, got {got}")
    if not all(isinstance(v, list) and len(v) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                           for c in v) for v in value):
        raise InputError(f"{source}: {key} must be a list of [x, y] number pairs")
    polygon = np.asarray(value, dtype=np.float64)
    if not np.isfinite(polygon).all():
        raise InputError(f"{source}: {key} must hold finite coordinates")
    from binseg.localization.bin import polygon_area

    if polygon_area(polygon) <= 0:
        raise InputError(f"{source}: {key} must be a counter-clockwise outline with a positive area")
    return polygon


def check_geometry_record(record: dict, *, source: str) -> dict:
    """The geometry fields of a detection or cell record, checked and converted; InputError names source."""
    from binseg.localization.bin import KINDS

    if not isinstance(record, dict):
        raise InputError(f"{source} must hold a JSON object, got {type(record).__name__}")
    kind = record.get("kind")
    if kind not in KINDS:
        raise InputError(f"{source}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    support = record.get("support_plane")
    roi = record.get("roi")
    if (not isinstance(roi, list) or len(roi) != 4
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in roi)
            or not (roi[0] < roi[1] and roi[2] < roi[3])):
        raise InputError(f"{source}: roi must be [x_min, x_max, y_min, y_max] with min < max, got {roi!r}")
    return {
        "kind": kind,
        "floor_plane": _plane(record.get("floor_plane"), "floor_plane", source),
        "support_plane": None if support is None else _plane(support, "support_plane", source),
        "inner_polygon_xy": _polygon(record.get("inner_polygon_xy"), "inner_polygon_xy", source),
        "floor_polygon_xy": _polygon(record.get("floor_polygon_xy"), "floor_polygon_xy", source),
        "rim_z": float(_number(record, "rim_z", source)),
        "floor_z": float(_number(record, "floor_z", source)),
        "roi": tuple(float(v) for v in roi),
    }


#: A cell file is a few kilobytes; refuse to parse anything much larger.
MAX_CELL_BYTES = 16 * 1024 * 1024


def write_cell(path: str | os.PathLike, cell: Cell) -> Path:
    from binseg.io.atomic import atomic_write_json

    return atomic_write_json(path, cell.to_json())


def read_cell(path: str | os.PathLike) -> Cell:
    """Read and check a cell.json; InputError (naming the file) for anything malformed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"cell file not found: {path}")
    if path.stat().st_size > MAX_CELL_BYTES:
        raise InputError(f"cell file {path} is {path.stat().st_size} bytes, more than a cell file can be "
                         f"({MAX_CELL_BYTES}); is it the right file?")
    try:
        record = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"cell file {path} is not valid JSON ({error}); measure it again with binseg cell")
    return Cell.from_json(record, source=f"cell file {path}")
