"""Pose estimation, stage 0: a CAD file -> PartModel (surface samples with normals, symmetries), cached on disk.

load_part_model(path, units=...) reads STL/OBJ/PLY/OFF with trimesh and keeps the file's own part frame
(the poses we report are of that frame); part_model_from_mesh() wraps a mesh already in metres.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.io.atomic import atomic_write_npz
from binseg.io.clouds import UNITS

#: Largest side of a plausible workpiece, metres; outside it the CAD units are probably wrong.
PLAUSIBLE_PART_SIZE = (0.003, 1.5)
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off")
#: CAD files above this size are refused before trimesh allocates for them.
MAX_CAD_BYTES = 256 * 2**20
#: Surface samples kept per model; spacing follows from the part's area (about 2 mm on a 120 x 80 plate).
NUM_SAMPLES = 3000
#: A rotation is a symmetry when it moves the samples less than this fraction of the diameter off the surface.
SYMMETRY_TOLERANCE = 0.002
#: Bumped whenever what the cache holds changes meaning.
CACHE_VERSION = 2


@dataclass(frozen=True, eq=False)
class PartModel:
    """A rigid part as the pose estimator sees it. All arrays in the part frame of the CAD file, metres.

    points, normals : (M, 3) float32 — evenly spaced surface samples and their outward unit normals.
    vertices, faces : (V, 3) float64 and (F, 3) int64 — the mesh, for pictures and posed PLY files.
    centre : (3,) float64 — area-weighted centroid of the surface; every symmetry keeps it in place.
    symmetries : (S, 4, 4) float64 — T_part_from_part, the discrete symmetry group (identity first).
    symmetry_axis : (3,) float64 unit vector through `centre`, or None — a continuous rotational symmetry
        (washer, ring); `symmetries` then holds the flips that combine with it.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    centre: np.ndarray
    symmetries: np.ndarray
    symmetry_axis: np.ndarray | None = None

    @property
    def extents(self) -> np.ndarray:
        """(3,) float64 — axis-aligned bounding-box size in the part frame, metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    @property
    def diameter(self) -> float:
        """Largest distance between two surface points (the BOP object diameter), metres."""
        from scipy.spatial import ConvexHull

        hull = self.points[ConvexHull(self.points.astype(np.float64)).vertices].astype(np.float64)
        return float(np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1)).max())

    @property
    def thickness(self) -> float:
        """Smallest principal extent of the samples, metres: the sheet thickness of a flat part."""
        centred = self.points - self.points.mean(axis=0)
        _, _, axes = np.linalg.svd(centred, full_matrices=False)
        projected = centred @ axes.T
        return float((projected.max(axis=0) - projected.min(axis=0)).min())


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _about_centre(rotation: np.ndarray, centre: np.ndarray) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = centre - rotation @ centre
    return transform


def _is_symmetry(surface, points: np.ndarray, transform: np.ndarray, tolerance: float) -> bool:
    moved = (points @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)
    distance = surface.compute_distance(moved).numpy()
    return bool(distance.max() <= tolerance)


def _close_group(generators: list[np.ndarray], limit: int = 96) -> np.ndarray:
    """All products of the generators (a finite rotation group), identity first."""
    group = [np.eye(4)]
    frontier = [np.eye(4)]
    while frontier and len(group) < limit:
        new = []
        for element in frontier:
            for generator in generators:
                product = generator @ element
                if not any(np.abs(product - known).max() < 1e-6 for known in group):
                    group.append(product)
                    new.append(product)
        frontier = new
    return np.stack(group)


def surface_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact area-weighted centroid (3,) and principal axes (3, 3) (rows, largest spread first) of a mesh surface.

    Exact rather than from samples: a symmetry test about an axis tilted by sampling noise fails on long parts.
    """
    corners = vertices[faces]                                            # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    centre = (area[:, None] * corners.mean(axis=1)).sum(axis=0) / area.sum()
    local = corners - centre
    total = local.sum(axis=1)
    # Second moment of a uniform triangle: (sum of v v^T over its corners + s s^T) / 12, s = sum of corners.
    second = (np.einsum("fki,fkj->fij", local, local) + np.einsum("fi,fj->fij", total, total)) / 12.0
    covariance = (area[:, None, None] * second).sum(axis=0) / area.sum()
    _, vectors = np.linalg.eigh(covariance)
    axes = vectors[:, ::-1].T.copy()
    # CAD parts are drawn with their symmetry axes along the frame axes: snap axes within 2 degrees to them.
    for row in range(3):
        nearest = np.argmax(np.abs(axes[row]))
        if abs(axes[row, nearest]) > np.cos(np.radians(2.0)):
            axes[row] = np.sign(axes[row, nearest]) * np.eye(3)[nearest]
    return centre, axes


def find_symmetries(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, diameter: float,
                    tolerance: float = SYMMETRY_TOLERANCE) -> tuple[np.ndarray, np.ndarray | None]:
    """The part's symmetries found from its mesh: rotations about its principal axes through its surface
    centroid by 360/n degrees (n = 2..24) that move every sample of `points` less than
    tolerance * diameter off the mesh surface; for an n-fold axis (n >= 3) also the 180-degree flips about
    perpendicular axes (a flange turned over). An axis that keeps rotations by 360/7, 360/11 and 360/13
    degrees is continuous (a washer).

    Returns (symmetries (S, 4, 4) float64 T_part_from_part, identity first; continuous axis (3,) or None).
    """
    import open3d as o3d

    surface = o3d.t.geometry.RaycastingScene()
    surface.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    tol = tolerance * diameter
    centre, axes = surface_moments(vertices, faces)

    def holds(axis, angle):
        return _is_symmetry(surface, points, _about_centre(_rotation_about(axis, angle), centre), tol)

    generators, continuous = [], None
    for index, axis in enumerate(axes):
        if continuous is None and all(holds(axis, 2 * np.pi / n) for n in (7, 11, 13)):
            continuous = axis
            folds = 36
        else:
            folds = next((n for n in range(24, 1, -1) if holds(axis, 2 * np.pi / n)), 1)
            if folds > 1:
                generators.append(_about_centre(_rotation_about(axis, 2 * np.pi / folds), centre))
        if folds >= 3:
            # Flips about perpendicular axes, tried at steps of half the fold angle from a principal axis.
            other = axes[(index + 1) % 3]
            for step in range(2 * folds):
                flip_axis = _rotation_about(axis, step * np.pi / folds / 2) @ other
                if holds(flip_axis, np.pi):
                    generators.append(_about_centre(_rotation_about(flip_axis, np.pi), centre))
                    break
            break  # an n-fold axis with its flips is the whole group of a rigid part (no cube-like parts)
    if continuous is not None:
        # The continuous axis is handled by the error measures; the group keeps only one flip (R c = -c).
        generators = [g for g in generators if g[:3, :3] @ continuous @ continuous < -0.5][:1]
    return _close_group(generators), continuous


def _sample_surface(vertices: np.ndarray, faces: np.ndarray, num_samples: int, seed: int = 0):
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face_index = trimesh.sample.sample_surface_even(mesh, num_samples, seed=seed)
    if len(points) < num_samples // 2:  # even sampling rejects too many on tiny faces; fill up uniformly
        more, more_index = trimesh.sample.sample_surface(mesh, num_samples - len(points), seed=seed)
        points, face_index = np.vstack([points, more]), np.concatenate([face_index, more_index])
    return points.astype(np.float32), mesh.face_normals[face_index].astype(np.float32)


def part_model_from_mesh(vertices: np.ndarray, faces: np.ndarray, *, name: str = "part",
                         num_samples: int = NUM_SAMPLES, symmetries: np.ndarray | None = None,
                         symmetry_axis: np.ndarray | None = None) -> PartModel:
    """A PartModel from a triangle mesh already in metres (e.g. a simulator Workpiece's mesh).

    vertices : (V, 3) float — metres, part frame. faces : (F, 3) int.
    symmetries, symmetry_axis : declare the symmetry group instead of searching for it
        ((S, 4, 4) T_part_from_part with the identity first; a unit axis through the samples' centroid).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise InputError(f"vertices of {name} must be a finite (V, 3) array, got shape {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"faces of {name} must be a non-empty (F, 3) array of vertex indices, got shape {faces.shape}")
    points, normals = _sample_surface(vertices, faces, num_samples)
    centre, _ = surface_moments(vertices, faces)          # exact: on every symmetry axis
    model = PartModel(name=name, points=points, normals=normals, vertices=vertices, faces=faces, centre=centre,
                      symmetries=np.eye(4)[None])
    if symmetries is None:
        found, axis = find_symmetries(vertices, faces, points.astype(np.float64), diameter=model.diameter)
    else:
        found = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
        axis = None if symmetry_axis is None else np.asarray(symmetry_axis, dtype=np.float64)
    return PartModel(name=name, points=points, normals=normals, vertices=vertices, faces=faces, centre=centre,
                     symmetries=found, symmetry_axis=axis)


def _read_mesh(path: Path):
    import trimesh

    if not path.is_file():
        raise FileNotFoundError(f"workpiece CAD file not found: {path}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"workpiece CAD file {path} must be a mesh ({', '.join(MESH_SUFFIXES)}), "
                         f"got {path.suffix or 'no suffix'}")
    size = path.stat().st_size
    if size == 0:
        raise InputError(f"workpiece CAD file {path} is empty")
    if size > MAX_CAD_BYTES:
        raise InputError(f"workpiece CAD file {path} must be at most {MAX_CAD_BYTES >> 20} MiB, got {size >> 20} MiB; "
                         "decimate the mesh")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as error:  # trimesh raises many types for corrupt files
        raise InputError(f"workpiece CAD file {path} could not be read as a mesh ({type(error).__name__}: {error})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"workpiece CAD file {path} must hold triangles, got none (a point cloud or an empty mesh?)")
    if mesh.area <= 0 or not np.isfinite(mesh.vertices).all():
        raise InputError(f"workpiece CAD file {path} has no surface area (degenerate triangles or non-finite vertices)")
    return mesh


def default_cache_dir() -> Path:
    """$BINSEG_CACHE/pose, else ~/.cache/binseg/pose."""
    root = os.environ.get("BINSEG_CACHE") or Path.home() / ".cache" / "binseg"
    return Path(root) / "pose"


_CACHE_FIELDS = ("points", "normals", "vertices", "faces", "centre", "symmetries", "symmetry_axis")


def _read_cached(path: Path, name: str) -> PartModel | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in _CACHE_FIELDS}
    except (OSError, ValueError, KeyError):  # a damaged cache entry is rebuilt, never trusted
        return None
    axis = arrays.pop("symmetry_axis")
    return PartModel(name=name, symmetry_axis=axis if axis.size == 3 else None, **arrays)


def load_part_model(path: str | os.PathLike, *, units: str = "mm", num_samples: int = NUM_SAMPLES,
                    cache_dir: str | os.PathLike | None = None) -> PartModel:
    """Read a CAD file in `units` (m, cm, mm, inch) and build its PartModel, cached by file content.

    The part frame is the file's own (not re-centred): poses found with the model place the file's origin.
    A size outside PLAUSIBLE_PART_SIZE is refused with the size read and the units that would fit.
    cache_dir : where models are cached (default default_cache_dir()); False-y string "" disables caching.

    Examples
    --------
    >>> import tempfile, trimesh
    >>> folder = Path(tempfile.mkdtemp())
    >>> _ = trimesh.creation.box(extents=[40, 30, 5]).export(folder / "block.stl")
    >>> model = load_part_model(folder / "block.stl", units="mm", num_samples=500, cache_dir=folder)
    >>> model.extents.round(3).tolist(), len(model.symmetries)
    ([0.04, 0.03, 0.005], 4)
    """
    if units not in UNITS:
        raise InputError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    path = Path(path)
    mesh = _read_mesh(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:24]
    cache_file = None
    if cache_dir != "":
        cache_file = Path(cache_dir or default_cache_dir()) / f"{digest}_{units}_{num_samples}_v{CACHE_VERSION}.npz"
        if cache_file.is_file():
            cached = _read_cached(cache_file, path.stem)
            if cached is not None:
                return cached
    scale = UNITS[units]
    largest = float(mesh.extents.max()) * scale
    low, high = PLAUSIBLE_PART_SIZE
    if not low <= largest <= high:
        fits = [name for name, factor in UNITS.items() if low <= mesh.extents.max() * factor <= high]
        hint = f"; try --units {' or '.join(fits)}" if fits else ""
        raise InputError(f"workpiece CAD file {path} read as {largest:.4g} m across in {units}, which is not a "
                         f"plausible part size ({low * 1000:g} mm to {high:g} m){hint}")
    model = part_model_from_mesh(mesh.vertices * scale, mesh.faces, name=path.stem, num_samples=num_samples)
    if cache_file is not None:
        atomic_write_npz(cache_file, **{key: getattr(model, key) for key in _CACHE_FIELDS[:-1]},
                         symmetry_axis=np.zeros(0) if model.symmetry_axis is None else model.symmetry_axis)
    return model
