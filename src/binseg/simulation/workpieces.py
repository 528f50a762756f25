"""Workpiece models for the simulator: twelve built-in parts, a random-shape generator, and user CAD files.

A Workpiece carries a visual mesh (what the sensor sees) and convex collision pieces (what pybullet
simulates), both in the part frame: metres, origin at the centre of mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.types import UNITS

#: Density of steel, kg / m^3: every built-in part is sheet or bar steel.
STEEL_DENSITY = 7850.0
#: Sizes outside this range (largest side, metres) are taken as a units mistake.
PLAUSIBLE_PART_SIZE = (0.003, 1.5)


@dataclass(frozen=True, eq=False)
class Workpiece:
    """A rigid part.

    name : built-in name, "random:<kind>" or the CAD file stem.
    vertices : (V, 3) float64 — metres, part frame (origin at the centre of mass).
    faces : (F, 3) int64 — triangles of the visual mesh.
    convex_pieces : tuple of (K, 3) float64 vertex arrays, part frame; their convex hulls are the
        collision shape (one piece = the convex hull of the whole part).
    mass : kilograms.
    params : how it was made (dimensions in metres), written to scan.json.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    convex_pieces: tuple
    mass: float
    params: dict = field(default_factory=dict)

    @property
    def extents(self) -> np.ndarray:
        """(3,) float64 — size of the axis-aligned bounding box in the part frame, metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    @property
    def radius(self) -> float:
        """Distance from the centre of mass to the farthest vertex, metres."""
        return float(np.linalg.norm(self.vertices, axis=1).max())


def _finish(name: str, mesh, pieces=None, params=None, density: float = STEEL_DENSITY) -> Workpiece:
    """Centre a trimesh mesh (and its collision pieces) on its centre of mass and wrap it."""
    import trimesh

    if pieces is None:
        pieces = [mesh]
    volume = float(abs(mesh.volume)) if mesh.is_volume else float(mesh.convex_hull.volume)
    centre = mesh.center_mass if mesh.is_volume else mesh.convex_hull.center_mass
    vertices = np.asarray(mesh.vertices, dtype=np.float64) - centre
    hulls = []
    for piece in pieces:
        points = np.asarray(piece.vertices if isinstance(piece, trimesh.Trimesh) else piece, dtype=np.float64)
        hull = trimesh.convex.convex_hull(points - centre)
        hulls.append(np.asarray(hull.vertices, dtype=np.float64))
    return Workpiece(name=name, vertices=vertices, faces=np.asarray(mesh.faces, dtype=np.int64),
                     convex_pieces=tuple(hulls), mass=max(volume * density, 1e-3),
                     params=dict(params or {}))


def workpiece_from_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, *, convex_pieces=None,
                        density: float = STEEL_DENSITY) -> Workpiece:
    """A Workpiece from a triangle mesh in metres (any frame; it is re-centred on its centre of mass).

    vertices : (V, 3) float, metres; faces : (F, 3) int. convex_pieces : optional list of (K, 3) vertex
    arrays in the same frame for the collision shape (default: the convex hull of the mesh).

    Examples
    --------
    >>> import trimesh
    >>> box = trimesh.creation.box(extents=(0.1, 0.08, 0.01))
    >>> part = workpiece_from_mesh("plate", box.vertices, box.faces)
    >>> part.extents.round(3).tolist(), round(part.mass, 3)
    ([0.1, 0.08, 0.01], 0.628)
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)
    if len(mesh.faces) == 0:
        raise InputError(f"workpiece {name} must have triangles, got none")
    pieces = None if convex_pieces is None else [np.asarray(v, np.float64) for v in convex_pieces]
    return _finish(name, mesh, pieces, {}, density=density)


# --- 2D outlines --------------------------------------------------------------------------------------

def _plate(outline, thickness: float):
    """A flat plate: shapely polygon (metres, holes allowed) extruded by thickness along z."""
    import trimesh

    return trimesh.creation.extrude_polygon(outline, thickness)


def _circle(x: float, y: float, radius: float):
    from shapely.geometry import Point

    return Point(x, y).buffer(radius, quad_segs=12)


def _rounded_rectangle(width: float, height: float, corner: float):
    from shapely.geometry import box

    return box(-width / 2 + corner, -height / 2 + corner, width / 2 - corner, height / 2 - corner).buffer(
        corner, quad_segs=6)


def _with_holes(outline, holes):
    for hole in holes:
        outline = outline.difference(hole)
    return outline


def _profile_part(legs: list[tuple[float, float, float, float]], length: float):
    """Sheet-metal profile (L, U, Z): rectangles (x0, y0, x1, y1) in the profile plane, extruded by length.

    Returns the mesh and one box per leg as the convex decomposition (the convex hull of an L or a U
    would fill its inside and make the parts stack wrongly)."""
    import trimesh
    from shapely.geometry import box
    from shapely.ops import unary_union

    outline = unary_union([box(*leg) for leg in legs])
    mesh = trimesh.creation.extrude_polygon(outline, length)
    pieces = [trimesh.creation.extrude_polygon(box(*leg), length) for leg in legs]
    return mesh, pieces


def _gear_outline(radius: float, num_teeth: int, tooth: float):
    from shapely.geometry import Polygon

    angles = np.linspace(0, 2 * np.pi, num_teeth * 4, endpoint=False)
    radii = np.tile([radius - tooth, radius, radius, radius - tooth], num_teeth)
    return Polygon(np.column_stack([radii * np.cos(angles), radii * np.sin(angles)]))


# --- the twelve built-in parts ------------------------------------------------------------------------

def _arc_pieces(vertices: np.ndarray, angle: np.ndarray) -> list[np.ndarray]:
    """A ring's collision pieces: its vertices in 8 overlapping arcs by their angle about its axis (the ring's
    convex hull would be a solid disc)."""
    return [vertices[(angle >= low - 0.05) & (angle <= low + np.pi / 4 + 0.05)]
            for low in np.linspace(-np.pi, np.pi, 8, endpoint=False)]


def _plate_holes():
    from shapely.geometry import box

    outline = _with_holes(box(-0.06, -0.04, 0.06, 0.04),
                          [_circle(x, y, 0.005) for x in (-0.045, 0.045) for y in (-0.025, 0.025)]
                          + [_circle(0, 0, 0.012)])
    return _plate(outline, 0.004), None, {"size": [0.12, 0.08, 0.004]}


def _washer():
    outline = _with_holes(_circle(0, 0, 0.03), [_circle(0, 0, 0.012)])
    return _plate(outline, 0.003), None, {"outer_diameter": 0.06, "inner_diameter": 0.024, "thickness": 0.003}


def _l_bracket():
    t = 0.003
    mesh, pieces = _profile_part([(0, 0, 0.06, t), (0, t, t, 0.04)], 0.05)
    return mesh, pieces, {"legs": [0.06, 0.04], "width": 0.05, "thickness": t}


def _channel():
    t = 0.0025
    mesh, pieces = _profile_part([(0, 0, 0.05, t), (0, t, t, 0.025), (0.05 - t, t, 0.05, 0.025)], 0.12)
    return mesh, pieces, {"width": 0.05, "height": 0.025, "length": 0.12, "thickness": t}


def _z_bracket():
    t = 0.002
    mesh, pieces = _profile_part([(0, 0, 0.03, t), (0.03 - t, t, 0.03, 0.03), (0.03 - t, 0.03, 0.06, 0.03 + t)], 0.04)
    return mesh, pieces, {"flange": 0.03, "web": 0.03, "width": 0.04, "thickness": t}


def _gusset():
    from shapely.geometry import Polygon

    outline = _with_holes(Polygon([(0, 0), (0.08, 0), (0, 0.08)]), [_circle(0.02, 0.02, 0.006)])
    return _plate(outline, 0.005), None, {"legs": 0.08, "thickness": 0.005}


def _slotted_plate():
    from shapely.geometry import LineString, box

    slots = [LineString([(x, -0.008), (x, 0.008)]).buffer(0.004) for x in (-0.045, 0.045)]
    outline = _with_holes(box(-0.075, -0.02, 0.075, 0.02), slots)
    return _plate(outline, 0.003), None, {"size": [0.15, 0.04, 0.003]}


def _flange():
    holes = [_circle(0, 0, 0.02)] + [_circle(0.037 * math.cos(a), 0.037 * math.sin(a), 0.004)
                                     for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    return _plate(_with_holes(_circle(0, 0, 0.05), holes), 0.008), None, {"diameter": 0.1, "thickness": 0.008}


def _mounting_plate():
    holes = [_circle(x, y, 0.004) for x in (-0.04, 0.04) for y in (-0.04, 0.04)]
    outline = _with_holes(_rounded_rectangle(0.1, 0.1, 0.008), holes)
    return _plate(outline, 0.0015), None, {"size": [0.1, 0.1, 0.0015]}


def _t_plate():
    from shapely.geometry import box
    from shapely.ops import unary_union

    outline = unary_union([box(-0.05, 0.02, 0.05, 0.04), box(-0.012, -0.06, 0.012, 0.02)])
    outline = _with_holes(outline, [_circle(x, 0.03, 0.004) for x in (-0.035, 0.035)] + [_circle(0, -0.045, 0.004)])
    mesh = _plate(outline, 0.006)
    pieces = [_plate(box(-0.05, 0.02, 0.05, 0.04), 0.006), _plate(box(-0.012, -0.06, 0.012, 0.02), 0.006)]
    return mesh, pieces, {"size": [0.1, 0.1, 0.006]}


def _gear_shaft():
    import trimesh

    shaft = trimesh.creation.cylinder(radius=0.01, height=0.15, sections=20)
    gear = _plate(_gear_outline(0.03, 16, 0.004), 0.02)
    gear.apply_translation([0, 0, -0.01 + 0.02])
    mesh = trimesh.util.concatenate([shaft, gear])
    return mesh, [shaft, gear], {"shaft": [0.02, 0.15], "gear": [0.06, 0.02]}


def _ring_screw():
    import trimesh

    major, minor = 0.02, 0.005
    ring = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=24, minor_sections=10)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    ring.apply_translation([0, 0, major + 0.05])
    shank = trimesh.creation.cylinder(radius=0.006, height=0.05, sections=16)
    shank.apply_translation([0, 0, 0.025 + minor / 2])
    mesh = trimesh.util.concatenate([ring, shank])
    vertices = ring.vertices - [0, 0, major + 0.05]
    pieces = [shank] + _arc_pieces(ring.vertices, np.arctan2(vertices[:, 2], vertices[:, 0]))
    return mesh, pieces, {"ring_diameter": 2 * major, "wire": 2 * minor, "shank": [0.012, 0.05]}


_BUILTIN = {
    "plate_holes": _plate_holes,
    "washer": _washer,
    "l_bracket": _l_bracket,
    "channel": _channel,
    "z_bracket": _z_bracket,
    "gusset": _gusset,
    "slotted_plate": _slotted_plate,
    "flange": _flange,
    "mounting_plate": _mounting_plate,
    "t_plate": _t_plate,
    "gear_shaft": _gear_shaft,
    "ring_screw": _ring_screw,
}
_DESCRIPTIONS = {
    "plate_holes": "flat plate 120 x 80 x 4 mm with five holes",
    "washer": "washer 60 / 24 mm, 3 mm thick",
    "l_bracket": "bent L bracket 60 x 40 x 50 mm, 3 mm sheet",
    "channel": "U channel 50 x 25 x 120 mm, 2.5 mm sheet",
    "z_bracket": "Z bracket 60 x 33 x 40 mm, 2 mm sheet",
    "gusset": "triangular gusset 80 x 80 mm with a hole, 5 mm",
    "slotted_plate": "plate 150 x 40 x 3 mm with two slots",
    "flange": "round flange 100 mm with seven holes, 8 mm",
    "mounting_plate": "rounded plate 100 x 100 x 1.5 mm with four holes",
    "t_plate": "T-shaped plate 100 x 100 x 6 mm with three holes",
    "gear_shaft": "shaft 20 x 150 mm with a 16-tooth gear 60 mm",
    "ring_screw": "eye bolt: 40 mm ring on a 12 x 50 mm shank",
}
RANDOM_NAME = "random"
RANDOM_KINDS = ("box", "cylinder", "ring", "bent_plate", "blob")
#: Large flat parts drawn per part: sheet-metal blanks, cartons and bent sheets whose flat tops span much of
#: the network's view, so a model sees plates lying on the floor and on each other, and box tops, as parts.
RANDOM_FLAT_NAME = "random_flat"
RANDOM_FLAT_KINDS = ("plate", "carton", "bent_sheet")
RANDOM_FLAT_SIZE = (0.08, 0.35)
#: Wire-formed parts drawn per part: rings, bent wires and coils, whose thin strands leave the floor visible
#: between them, so that a pile of them reads as parts and not as a rough floor.
RANDOM_WIRE_NAME = "random_wire"
RANDOM_WIRE_KINDS = ("torus", "bent_wire", "coil")
RANDOM_WIRE_RADIUS = (0.0015, 0.005)
RANDOM_NAMES = (RANDOM_NAME, RANDOM_FLAT_NAME, RANDOM_WIRE_NAME)


def list_workpieces() -> dict[str, str]:
    """Built-in workpiece names -> one-line description (plus the random-shape generator)."""
    names = dict(_DESCRIPTIONS)
    names[RANDOM_NAME] = "a different random shape per part: " + ", ".join(RANDOM_KINDS)
    names[RANDOM_FLAT_NAME] = (f"a different large flat part per part ({RANDOM_FLAT_SIZE[0] * 1000:.0f}-"
                               f"{RANDOM_FLAT_SIZE[1] * 1000:.0f} mm, at most 80 % of the bin's width): "
                               + ", ".join(RANDOM_FLAT_KINDS))
    names[RANDOM_WIRE_NAME] = (f"a different wire-formed part per part ({RANDOM_WIRE_RADIUS[0] * 2000:.0f}-"
                               f"{RANDOM_WIRE_RADIUS[1] * 2000:.0f} mm wire): " + ", ".join(RANDOM_WIRE_KINDS))
    return names


def builtin_workpiece(name: str) -> Workpiece:
    """One of the twelve built-in parts by name (see list_workpieces())."""
    if name not in _BUILTIN:
        choices = ", ".join(sorted(list_workpieces()))
        raise InputError(f"unknown workpiece {name!r}; choose from: {choices}, or give a CAD file (STL/OBJ/PLY)")
    mesh, pieces, params = _BUILTIN[name]()
    return _finish(name, mesh, pieces, params)


# --- random shapes --------------------------------------------------------------------------------------

def random_workpiece(rng: np.random.Generator, kind: str | None = None) -> Workpiece:
    """A random part so a model learns "object versus bin" beyond the built-in shapes.

    kind : one of RANDOM_KINDS, or None to draw one. Largest sizes are log-uniform in 30-200 mm.
    """
    import trimesh

    kind = RANDOM_KINDS[int(rng.integers(len(RANDOM_KINDS)))] if kind is None else kind
    if kind not in RANDOM_KINDS:
        raise InputError(f"random shape kind must be one of {', '.join(RANDOM_KINDS)}, got {kind!r}")
    size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.2))))
    pieces = None
    if kind == "box":
        dims = size * np.array([1.0, rng.uniform(0.2, 1.0), rng.uniform(0.02, 0.6)])
        dims = np.maximum(dims, 0.0015)
        mesh = trimesh.creation.box(extents=dims)
        params = {"extents": dims.tolist()}
    elif kind == "cylinder":
        radius, length = size * rng.uniform(0.1, 0.5), size
        mesh = trimesh.creation.cylinder(radius=radius, height=length, sections=20)
        params = {"radius": radius, "length": length}
    elif kind == "ring":
        outer = size / 2
        inner = outer * rng.uniform(0.3, 0.8)
        thickness = max(size * rng.uniform(0.02, 0.3), 0.0015)
        mesh = trimesh.creation.annulus(r_min=inner, r_max=outer, height=thickness, sections=24)
        pieces = _arc_pieces(mesh.vertices, np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0]))
        params = {"outer_radius": outer, "inner_radius": inner, "thickness": thickness}
    elif kind == "bent_plate":
        thickness = max(size * rng.uniform(0.01, 0.05), 0.0015)
        first, second = size * rng.uniform(0.3, 0.7), size * rng.uniform(0.2, 0.6)
        width = size * rng.uniform(0.2, 0.8)
        bend = rng.uniform(np.pi / 6, np.pi * 0.75)
        leg_a = trimesh.creation.box(extents=[first, width, thickness])
        leg_a.apply_translation([-first / 2, 0, 0])
        leg_b = trimesh.creation.box(extents=[second, width, thickness])
        leg_b.apply_translation([second / 2, 0, 0])
        leg_b.apply_transform(trimesh.transformations.rotation_matrix(bend, [0, 1, 0]))
        mesh = trimesh.util.concatenate([leg_a, leg_b])
        pieces = [leg_a, leg_b]
        params = {"legs": [first, second], "width": width, "thickness": thickness, "bend_rad": bend}
    else:
        axes = size / 2 * np.array([1.0, rng.uniform(0.3, 1.0), rng.uniform(0.15, 1.0)])
        sphere = trimesh.creation.icosphere(subdivisions=2)
        bumps = 1 + 0.25 * rng.standard_normal(len(sphere.vertices))
        points = sphere.vertices * np.clip(bumps, 0.6, 1.4)[:, None] * axes
        mesh = trimesh.convex.convex_hull(points)
        params = {"semi_axes": axes.tolist()}
    return _finish(f"random:{kind}", mesh, pieces, {"kind": kind, **params})


def random_flat_workpiece(rng: np.random.Generator, kind: str | None = None, *,
                          max_size: float = RANDOM_FLAT_SIZE[1]) -> Workpiece:
    """A random large flat part: a plate (rounded corners, some with holes), a carton (a flat box), or a bent
    sheet (one long flange).

    kind : one of RANDOM_FLAT_KINDS, or None to draw one. max_size : the longest side's upper bound, metres
    (the scene passes 80 % of the bin's width so that parts lie flat); sizes are log-uniform from
    RANDOM_FLAT_SIZE[0] up to it.
    """
    import trimesh

    kind = RANDOM_FLAT_KINDS[int(rng.integers(len(RANDOM_FLAT_KINDS)))] if kind is None else kind
    if kind not in RANDOM_FLAT_KINDS:
        raise InputError(f"random flat part kind must be one of {', '.join(RANDOM_FLAT_KINDS)}, got {kind!r}")
    high = float(np.clip(max_size, RANDOM_FLAT_SIZE[0], RANDOM_FLAT_SIZE[1]))
    length = float(np.exp(rng.uniform(np.log(RANDOM_FLAT_SIZE[0]), np.log(high))))
    width = length * float(rng.uniform(0.35, 1.0))
    pieces = None
    if kind == "plate":
        thickness = float(rng.uniform(0.0015, 0.01))
        corner = float(rng.uniform(0.0, 0.2)) * width
        outline = _rounded_rectangle(length, width, max(corner, 1e-4))
        num_holes = int(rng.integers(0, 5))
        holes = [_circle(rng.uniform(-0.3, 0.3) * length, rng.uniform(-0.3, 0.3) * width,
                         rng.uniform(0.03, 0.12) * width) for _ in range(num_holes)]
        mesh = _plate(_with_holes(outline, holes), thickness)  # collides as its hull: the holes are small
        params = {"size": [length, width, thickness], "holes": num_holes}
    elif kind == "carton":
        height = float(rng.uniform(0.015, max(0.02, min(0.09, 0.5 * width))))
        mesh = trimesh.creation.box(extents=[length, width, height])
        params = {"extents": [length, width, height]}
    else:
        thickness = float(rng.uniform(0.0015, 0.006))
        flange = width * float(rng.uniform(0.15, 0.5))
        bend = float(rng.uniform(np.pi / 3, np.pi / 2))
        base = trimesh.creation.box(extents=[length, width, thickness])
        leg = trimesh.creation.box(extents=[length, flange, thickness])
        leg.apply_translation([0, flange / 2, 0])
        leg.apply_transform(trimesh.transformations.rotation_matrix(bend, [1, 0, 0]))
        leg.apply_translation([0, width / 2, 0])
        mesh = trimesh.util.concatenate([base, leg])
        pieces = [base, leg]
        params = {"size": [length, width, thickness], "flange": flange, "bend_rad": bend}
    return _finish(f"random_flat:{kind}", mesh, pieces, {"kind": kind, **params})


def _wire_along(points: np.ndarray, radius: float, per_piece: int = 1):
    """A wire of the given radius along a polyline (K, 3): one cylinder per segment, and every per_piece
    consecutive segments one collision piece (the hull of the whole would be a solid; fewer pieces drop
    faster)."""
    import trimesh

    segments = [trimesh.creation.cylinder(radius=radius, segment=[a, b], sections=8)
                for a, b in zip(points[:-1], points[1:]) if np.linalg.norm(b - a) > 1e-6]
    pieces = [np.vstack([segment.vertices for segment in segments[i:i + per_piece]])
              for i in range(0, len(segments), per_piece)]
    return trimesh.util.concatenate(segments), pieces


def random_wire_workpiece(rng: np.random.Generator, kind: str | None = None) -> Workpiece:
    """A random wire-formed part: a ring of wire (a torus), a wire bent once or twice (a hook, a U, a
    Z), or a coil spring.

    kind : one of RANDOM_WIRE_KINDS, or None to draw one. Wire radii are uniform in RANDOM_WIRE_RADIUS; the
    largest sizes log-uniform in 30-150 mm.
    """
    import trimesh

    kind = RANDOM_WIRE_KINDS[int(rng.integers(len(RANDOM_WIRE_KINDS)))] if kind is None else kind
    if kind not in RANDOM_WIRE_KINDS:
        raise InputError(f"random wire part kind must be one of {', '.join(RANDOM_WIRE_KINDS)}, got {kind!r}")
    wire = float(rng.uniform(*RANDOM_WIRE_RADIUS))
    size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.15))))
    if kind == "torus":
        major = max(size / 2 - wire, 3 * wire)
        mesh = trimesh.creation.torus(major_radius=major, minor_radius=wire, major_sections=24, minor_sections=8)
        pieces = _arc_pieces(mesh.vertices, np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0]))
        params = {"major_radius": major, "wire_radius": wire}
    elif kind == "bent_wire":
        num_bends = int(rng.integers(1, 3))
        lengths = size * rng.uniform(0.3, 1.0, num_bends + 1)
        heading, point, points = 0.0, np.zeros(3), [np.zeros(3)]
        for index, length in enumerate(lengths):
            if index:
                heading += float(rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 4, np.pi * 0.9))
            point = point + length * np.array([np.cos(heading), np.sin(heading), 0.0])
            points.append(point)
        mesh, pieces = _wire_along(np.asarray(points), wire)
        params = {"lengths": lengths.tolist(), "wire_radius": wire}
    else:
        coil_radius = float(np.clip(size * rng.uniform(0.1, 0.3), 3 * wire, None))
        pitch = float(rng.uniform(2.5, 6.0)) * wire
        turns = float(np.clip(size / pitch, 1.5, 6.0))
        t = np.linspace(0.0, 2 * np.pi * turns, int(np.ceil(turns * 12)) + 1)
        # A collision piece per quarter turn.
        mesh, pieces = _wire_along(np.column_stack([coil_radius * np.cos(t), coil_radius * np.sin(t),
                                                    pitch * t / (2 * np.pi)]), wire, per_piece=3)
        params = {"coil_radius": coil_radius, "pitch": pitch, "turns": turns, "wire_radius": wire}
    return _finish(f"random_wire:{kind}", mesh, pieces, {"kind": kind, **params})


# --- user CAD ----------------------------------------------------------------------------------------

def _load_mesh(path: Path, what: str):
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    if path.suffix.lower() not in (".stl", ".obj", ".ply", ".off", ".glb", ".gltf"):
        raise InputError(f"{what} file {path} must be a mesh (STL, OBJ, PLY, OFF, GLB), got {path.suffix or 'no suffix'}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as error:  # trimesh raises many types for corrupt files
        raise InputError(f"{what} file {path} could not be read as a mesh ({type(error).__name__}: {error})")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{what} file {path} must hold a triangle mesh, got no triangles (a point cloud or an empty file?)")
    return mesh


def _check_units(units: str) -> float:
    if units not in UNITS:
        raise InputError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    return UNITS[units]


def load_workpiece(path: str | Path, *, units: str = "mm", density: float = STEEL_DENSITY) -> Workpiece:
    """A user's CAD part (STL/OBJ/PLY) in `units`; any orientation (parts are dropped randomly anyway).

    Open meshes are accepted (their convex hull gives mass and collision); sizes outside
    PLAUSIBLE_PART_SIZE are refused with the size read and a --units suggestion.
    """
    scale = _check_units(units)
    mesh = _load_mesh(path, "workpiece")
    mesh.apply_scale(scale)
    largest = float(mesh.extents.max())
    low, high = PLAUSIBLE_PART_SIZE
    if not low <= largest <= high:
        hint = _units_hint(largest / scale, low, high)
        raise InputError(f"workpiece {path} read as {largest:.4g} m across in {units}, which is not a plausible "
                         f"part size ({low * 1000:g} mm to {high:g} m){hint}")
    hull = mesh.convex_hull
    if hull.volume <= 1e-12:
        raise InputError(f"workpiece {path} is flat (zero volume); give a solid part")
    return _finish(Path(path).stem, mesh, [hull], {"file": str(path), "units": units}, density=density)


def _units_hint(raw_size: float, low: float, high: float) -> str:
    fits = [name for name, scale in UNITS.items() if low <= raw_size * scale <= high]
    return f"; try --units {' or '.join(fits)}" if fits else ""


def resolve_workpiece(spec: str | Path | Workpiece, *, units: str = "mm") -> Workpiece | str:
    """A Workpiece from a built-in name or a file path; a name of RANDOM_NAMES is returned as is (drawn per
    part)."""
    if isinstance(spec, Workpiece):
        return spec
    text = str(spec)
    if text in RANDOM_NAMES:
        return text
    if text in _BUILTIN:
        return builtin_workpiece(text)
    if Path(text).suffix or Path(text).exists():
        return load_workpiece(text, units=units)
    return builtin_workpiece(text)  # raises the list of choices
