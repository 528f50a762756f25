"""Procedural bins for scene randomization: drafted walls, rounded corners, rims and lips, stacking ribs,
feet, shallow trays, soft (deformed) totes, damaged and lattice bins, each with its exact inside outline.

BinShape (sizes in metres, angles in degrees) -> procedural_bin(shape) -> bins.Bin in the bin frame
(z = 0 the inner floor top, bin centred at the XY origin, opening up).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from binseg._checks import InputError
from binseg.simulation.bins import COLLISION_THICKNESS, Bin, _boxes_mesh, _collision_boxes, _lattice_walls

#: Arc segments per rounded corner and extra points per straight side of the outline rings: enough for a
#: soft tote's bulges to show, few enough that the wall's collision pieces stay cheap (one hull per segment).
CORNER_SEGMENTS = 4
SIDE_POINTS = 5
BIN_STYLES = ("solid", "lattice")


@dataclass(frozen=True)
class BinShape:
    """Parameters of a procedural bin.

    length, width, depth : inner floor length (x) and width (y), inner depth (z), metres.
    draft_deg : outward lean of the walls from vertical, degrees (0 = vertical walls); the opening is
        larger than the floor by depth * tan(draft) on every side.
    corner_radius : radius of the floor outline's corners, metres (0 = sharp).
    floor_fillet : radius of the rounded edge where the floor meets the walls, metres (0 = sharp): moulded totes
        have one, so the floor curves up into the walls instead of meeting them at a corner. At most half the
        depth; where it exceeds the corner radius the flat floor's corners are sharp.
    wall, floor_thickness : metres.
    rim_width : flat rim standing out beyond the outer wall top, metres; lip_height : a skirt hanging down
        from the rim's outer edge, metres.
    num_ribs : vertical stacking ribs on each long side (half as many on the short sides); rib_depth :
        how far they stand out, metres.
    foot_height : four feet under the corners, metres (0 = none).
    sag : soft tote: walls lean in or out by up to this much at the rim, varying around the bin, metres.
    crush : damaged bin: one corner's wall pushed in by this much at the rim, metres; notch_depth : a piece
        of the rim broken off this deep, metres.
    shape_seed : phases of the sag and where crush and notch are.
    style : "solid" (all of the above) or "lattice" (vertical barred walls; draft, rim, ribs, sag unused).
    """

    length: float = 0.56
    width: float = 0.36
    depth: float = 0.28
    draft_deg: float = 0.0
    corner_radius: float = 0.0
    floor_fillet: float = 0.0
    wall: float = 0.02
    floor_thickness: float = 0.02
    rim_width: float = 0.0
    lip_height: float = 0.0
    num_ribs: int = 0
    rib_depth: float = 0.01
    foot_height: float = 0.0
    sag: float = 0.0
    crush: float = 0.0
    notch_depth: float = 0.0
    shape_seed: int = 0
    style: str = "solid"
    name: str = "procedural"

    def __post_init__(self) -> None:
        if self.style not in BIN_STYLES:
            raise InputError(f"bin style must be one of {', '.join(BIN_STYLES)}, got {self.style!r}")
        for name in ("length", "width", "depth", "wall", "floor_thickness"):
            if not (math.isfinite(getattr(self, name)) and 0.003 <= getattr(self, name) <= 3.0):
                raise InputError(f"bin {name} must be between 0.003 and 3 m, got {getattr(self, name)!r}")
        if not 0.0 <= self.draft_deg <= 30.0:
            raise InputError(f"bin draft must be between 0 and 30 degrees, got {self.draft_deg!r}")
        if not 0.0 <= self.corner_radius <= min(self.length, self.width) / 2:
            raise InputError(f"bin corner radius must be between 0 and half the width "
                             f"({min(self.length, self.width) / 2:.3f} m), got {self.corner_radius!r}")
        for name in ("rim_width", "lip_height", "rib_depth", "foot_height", "sag", "crush", "notch_depth",
                     "floor_fillet"):
            if not (math.isfinite(getattr(self, name)) and 0.0 <= getattr(self, name) <= 0.5 * self.depth + 0.05):
                raise InputError(f"bin {name} must be between 0 and {0.5 * self.depth + 0.05:.3f} m, "
                                 f"got {getattr(self, name)!r}")

    def to_json(self) -> dict:
        return {key: (round(value, 6) if isinstance(value, float) else value) for key, value in asdict(self).items()}


def _outline(half_x: float, half_y: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Base points (M, 2) and outward unit normals (M, 2) of a rounded rectangle, counter-clockwise from
    the +x+y corner. Offsetting by d (points + d * normals) gives the rounded rectangle grown by d, so every
    ring of the bin (floor, rim, outer wall) is one offset of the same outline, point for point."""
    points, normals = [], []
    corners = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
    for k, (sx, sy) in enumerate(corners):
        centre = np.array([sx * (half_x - radius), sy * (half_y - radius)])
        start = k * math.pi / 2
        for angle in np.linspace(start, start + math.pi / 2, CORNER_SEGMENTS + 1):
            normal = np.array([math.cos(angle), math.sin(angle)])
            points.append(centre + radius * normal)
            normals.append(normal)
        side_normal = np.array([math.cos(start + math.pi / 2), math.sin(start + math.pi / 2)]).round(12)
        end = points[-1]
        next_sx, next_sy = corners[(k + 1) % 4]
        next_start = np.array([next_sx * (half_x - radius), next_sy * (half_y - radius)]) + radius * side_normal
        for t in np.linspace(0, 1, SIDE_POINTS + 2)[1:-1]:
            points.append(end + t * (next_start - end))
            normals.append(side_normal)
    return np.asarray(points), np.asarray(normals)


def _sag_profile(shape: BinShape, points: np.ndarray) -> np.ndarray:
    """(M,) outward displacement of each outline column at rim height, metres: the soft tote's lean
    (three low harmonics around the bin) and the damaged corner's crush. Zero at the floor, linear in
    height, so each wall piece stays a ruled surface and its collision hull is exact."""
    rng = np.random.default_rng([int(shape.shape_seed), 7])
    angle = np.arctan2(points[:, 1] / shape.width, points[:, 0] / shape.length)
    weights, phases = rng.uniform(-1, 1, 3), rng.uniform(0, 2 * math.pi, 3)
    harmonics = sum(w * np.cos((k + 1) * angle + p) for k, (w, p) in enumerate(zip(weights, phases)))
    profile = shape.sag * harmonics / max(float(np.abs(weights).sum()), 1e-9)
    if shape.crush > 0:
        where = rng.choice([0.25, 0.75, 1.25, 1.75]) * math.pi  # one of the four corners
        distance = np.angle(np.exp(1j * (angle - where)))
        profile -= shape.crush * np.exp(-(distance / 0.35) ** 2)
    return profile


def _notch_drop(shape: BinShape, points: np.ndarray) -> np.ndarray:
    """(M,) how far the rim is broken down at each column, metres (0 outside the notch)."""
    if shape.notch_depth <= 0:
        return np.zeros(len(points))
    rng = np.random.default_rng([int(shape.shape_seed), 11])
    angle = np.arctan2(points[:, 1] / shape.width, points[:, 0] / shape.length)
    where = rng.choice([0.0, 0.5, 1.0, 1.5]) * math.pi  # the middle of one side
    return np.where(np.abs(np.angle(np.exp(1j * (angle - where)))) < 0.2, shape.notch_depth, 0.0)


def _strip(first: int, second: int, count: int) -> np.ndarray:
    """Triangles joining ring `first` to ring `second` (both `count` points, closed loops)."""
    i = np.arange(count)
    j = (i + 1) % count
    return np.concatenate([np.stack([first + i, first + j, second + j], 1), np.stack([first + i, second + j, second + i], 1)])


def _fan(centre: int, first: int, count: int) -> np.ndarray:
    i = np.arange(count)
    return np.stack([np.full(count, centre), first + i, first + (i + 1) % count], 1)


def _hull(points) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    hull = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    return np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64)


def _dedupe(polygon: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated points (a sharp corner's collapsed arc)."""
    keep = np.linalg.norm(polygon - np.roll(polygon, 1, axis=0), axis=1) > 1e-9
    return polygon[keep]


def procedural_bin(shape: BinShape) -> Bin:
    """The Bin described by `shape`: visual mesh, collision pieces and exact inside outlines.

    Examples
    --------
    >>> b = procedural_bin(BinShape(length=0.4, width=0.3, depth=0.2, draft_deg=10.0, corner_radius=0.03))
    >>> round(float(b.rim_polygon_xy[:, 0].max()), 4)  # 0.2 + 0.2 * tan(10 deg)
    0.2353
    """
    if shape.style == "lattice":
        return _lattice_bin(shape)
    tan = math.tan(math.radians(shape.draft_deg))
    half_x, half_y, depth = shape.length / 2, shape.width / 2, shape.depth
    base, normals = _outline(half_x, half_y, shape.corner_radius)
    count = len(base)
    sag = _sag_profile(shape, base)
    top = depth - _notch_drop(shape, base)              # (M,) wall top height of each column

    def inner(z):                                         # the inside wall surface at heights z (M,)
        z = np.broadcast_to(np.asarray(z, dtype=np.float64), (count,))
        return base + ((z * tan + np.clip(z, 0, None) / depth * sag)[:, None]) * normals

    def outer(z, extra=0.0):
        return inner(z) + (shape.wall + extra) * normals

    lip = min(shape.lip_height, 0.5 * depth)
    fillet = min(shape.floor_fillet, 0.5 * float(top.min()), 0.45 * min(shape.length, shape.width))

    def inset(distance):  # the floor outline moved in by distance, its corners sharpening (never folding)
        return _outline(half_x - distance, half_y - distance, max(shape.corner_radius - distance, 0.0))[0]
    rings = [  # (xy (M, 2), z (M,))
        *_fillet_rings(inner, inset, base, fillet),                            # floor outline (and the fillet)
        (inner(top), top),                                                # inner rim edge
        (outer(top, shape.rim_width), top),                               # 2 rim outer edge
        (outer(top, shape.rim_width), top - lip),                         # 3 lip bottom
        (outer(top - lip), top - lip),                                    # 4 outer wall top
        (outer(-shape.floor_thickness), np.full(count, -shape.floor_thickness)),  # 5 outer bottom
    ]
    vertices = [np.column_stack([xy, z]) for xy, z in rings]
    vertices.append(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -shape.floor_thickness]]))
    vertices = np.concatenate(vertices)
    last = len(rings) - 1
    centre_top, centre_bottom = len(rings) * count, len(rings) * count + 1
    faces = [_fan(centre_top, 0, count)] + [_strip(k * count, (k + 1) * count, count) for k in range(last)]
    faces.append(_fan(centre_bottom, last * count, count))
    meshes = [(vertices, np.concatenate(faces).astype(np.int64))]
    ground_z = -shape.floor_thickness
    meshes += _ribs(shape, tan, lip)
    if shape.foot_height > 0:
        meshes += _feet(shape, ground_z)
        ground_z -= shape.foot_height
    vertices, faces = _merge(meshes)
    hulls = _wall_hulls(inner, normals, depth) + _fillet_hulls(inner, inset, normals, fillet)
    footprint = np.abs(vertices[:, :2]).max(axis=0)
    t = COLLISION_THICKNESS
    floor_box = ((0.0, 0.0, -t / 2), (float(footprint[0]) + t, float(footprint[1]) + t, t / 2))
    return Bin(name=shape.name, inner_size=(shape.length, shape.width, depth), vertices=vertices, faces=faces,
               collision_boxes=(floor_box,), collision_hulls=tuple(hulls), ground_z=float(ground_z),
               outer_half_xy=(float(footprint[0]), float(footprint[1])),
               params={"inner_size": [shape.length, shape.width, depth], "wall": shape.wall, "style": "procedural",
                       "shape": shape.to_json()},
               rim_polygon_xy=_dedupe(inner(depth)), floor_polygon_xy=_dedupe(inset(fillet)))


#: Rings of the floor-to-wall fillet (a quarter circle).
FILLET_STEPS = 6


def _fillet_rings(inner, inset, base: np.ndarray, fillet: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The rings from the flat floor's edge up the quarter circle of radius `fillet` to the wall (tangent to
    the floor and, up to the draft, to the wall); one ring at the floor outline when fillet is 0."""
    count = len(base)
    if fillet <= 0:
        return [(inner(0.0), np.zeros(count))]
    rings = []
    for angle in np.linspace(0.0, math.pi / 2, FILLET_STEPS + 1):
        z = fillet * (1 - math.cos(angle))
        rings.append((inset(fillet * (1 - math.sin(angle))) + (inner(z) - base), np.full(count, z)))
    return rings


def _fillet_hulls(inner, inset, normals: np.ndarray, fillet: float, thickness: float = 0.05) -> list[np.ndarray]:
    """Convex collision wedges under the fillet's chord (the arc itself is concave), so that parts rest on it
    rather than sink into it; they stand at most 0.3 * fillet above the arc."""
    if fillet <= 0:
        return []
    foot, top = inset(fillet), inner(fillet)
    pieces = []
    for i in range(len(normals)):
        j = (i + 1) % len(normals)
        near = [(*foot[k], 0.0) for k in (i, j)] + [(*top[k], fillet) for k in (i, j)]
        far = [(*(top[k] + thickness * normals[k]), fillet) for k in (i, j)]
        below = [(*(top[k] + thickness * normals[k]), -0.01) for k in (i, j)] + [(*foot[k], -0.01) for k in (i, j)]
        pieces.append(np.asarray(near + far + below))
    return pieces


def _wall_hulls(inner, normals: np.ndarray, depth: float, thickness: float = 0.05) -> list[np.ndarray]:
    """One convex collision piece per outline segment: the inside wall face from just below the floor to
    5 cm above the rim (a part resting on the rim edge stays in), thickened outward."""
    low, high = inner(-0.01), inner(depth + 0.05)
    pieces = []
    for i in range(len(low)):
        j = (i + 1) % len(low)
        face = [(*low[i], -0.01), (*low[j], -0.01), (*high[i], depth + 0.05), (*high[j], depth + 0.05)]
        face = np.asarray(face)
        out = face.copy()
        out[:2, :2] += thickness * normals[[i, j]]
        out[2:, :2] += thickness * normals[[i, j]]
        pieces.append(np.concatenate([face, out]))
    return pieces


def _ribs(shape: BinShape, tan: float, lip: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Vertical stacking ribs on the outer walls (sloped with the draft), from the bottom to under the rim."""
    if shape.num_ribs <= 0 or shape.rib_depth <= 0:
        return []
    meshes = []
    z_low, z_high = -shape.floor_thickness, shape.depth - lip
    half_thickness = 0.004
    for axis, half_along, half_across, count in ((0, shape.length / 2, shape.width / 2, shape.num_ribs),
                                                 (1, shape.width / 2, shape.length / 2, max(shape.num_ribs // 2, 1))):
        straight = half_along - shape.corner_radius
        for position in np.linspace(-straight, straight, count + 2)[1:-1]:
            for sign in (-1, 1):
                points = []
                for z in (z_low, z_high):
                    wall_out = half_across + shape.wall + z * tan
                    for across in (wall_out - 0.002, wall_out + shape.rib_depth):
                        for along in (position - half_thickness, position + half_thickness):
                            xy = [along, sign * across] if axis == 0 else [sign * across, along]
                            points.append((*xy, z))
                meshes.append(_hull(points))
    return meshes


def _feet(shape: BinShape, bottom_z: float) -> list[tuple[np.ndarray, np.ndarray]]:
    import trimesh

    size = min(0.06, shape.length / 4, shape.width / 4)
    meshes = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            box = trimesh.creation.box(extents=(size, size, shape.foot_height))
            box.apply_translation([sx * (shape.length / 2 - size / 2), sy * (shape.width / 2 - size / 2),
                                   bottom_z - shape.foot_height / 2])
            meshes.append((np.asarray(box.vertices), np.asarray(box.faces)))
    return meshes


def _merge(meshes) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, offset = [], [], 0
    for v, f in meshes:
        vertices.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f, np.int64) + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def _lattice_bin(shape: BinShape) -> Bin:
    inner = (shape.length, shape.width, shape.depth)
    vertices, faces = _boxes_mesh(_lattice_walls(inner, shape.wall))
    half_x, half_y = shape.length / 2, shape.width / 2
    rectangle = np.array([[half_x, half_y], [-half_x, half_y], [-half_x, -half_y], [half_x, -half_y]])
    return Bin(name=shape.name, inner_size=inner, vertices=vertices, faces=faces,
               collision_boxes=tuple(_collision_boxes(inner)), outer_half_xy=(half_x + shape.wall, half_y + shape.wall),
               params={"inner_size": list(inner), "wall": shape.wall, "style": "lattice", "shape": shape.to_json()},
               rim_polygon_xy=rectangle, floor_polygon_xy=rectangle.copy())
