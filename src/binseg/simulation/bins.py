"""Bin models for the simulator: parametric built-in bins (boxes in code) and users' bin meshes.

World frame of every scene: metres, z up, the top of the bin floor at z = 0, the bin centred at the
XY origin. A Bin carries a visual mesh (what the sensor sees) and collision shapes (what pybullet uses).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from binseg._checks import InputError

#: Collision floor and outer wall thickness, metres: measured here, a thin or concave floor lets thin
#: parts tunnel through it; 10 cm of box does not.
COLLISION_THICKNESS = 0.1
#: The visual bin floor thickness, metres; the ground the bin stands on is this far below z = 0.
FLOOR_THICKNESS = 0.02


@dataclass(frozen=True, eq=False)
class Bin:
    """A bin in the world frame.

    name : built-in name or file stem.
    inner_size : (x, y, z) inner length, width and depth, metres; the interior is
        |x| <= inner_size[0] / 2, |y| <= inner_size[1] / 2, 0 <= z <= inner_size[2].
    vertices, faces : (V, 3) float64 metres and (F, 3) int64, the visual mesh.
    collision_boxes : tuple of ((3,) centre, (3,) half extents) in metres, static boxes.
    collision_hulls : tuple of (K, 3) float64 vertex arrays, static convex pieces.
    collision_mesh : (vertices, faces) of a static concave mesh (user bins) or None.
    ground_z : height of the ground plane around the bin, metres (below 0).
    outer_half_xy : (2,) half of the outer footprint, metres (for camera framing).
    rim_polygon_xy, floor_polygon_xy : (K, 2) float64 or None, the inside outline of the opening at rim
        height and of the floor at z = 0, counter-clockwise, metres, bin frame; None = the rectangle
        +-inner_size / 2 (see truth.py).
    """

    name: str
    inner_size: tuple
    vertices: np.ndarray
    faces: np.ndarray
    collision_boxes: tuple
    collision_hulls: tuple = ()
    collision_mesh: tuple | None = None
    ground_z: float = -FLOOR_THICKNESS
    outer_half_xy: tuple = (0.0, 0.0)
    params: dict = field(default_factory=dict)
    rim_polygon_xy: np.ndarray | None = None
    floor_polygon_xy: np.ndarray | None = None

    @property
    def rim_z(self) -> float:
        return float(self.inner_size[2])

    @property
    def interior_half_xy(self) -> tuple[float, float]:
        """Half extents of the interior at its widest (the rim of a drafted bin), metres: a part whose
        centre lies outside has left the bin."""
        half = np.asarray(self.inner_size[:2], dtype=np.float64) / 2
        for polygon in (self.rim_polygon_xy, self.floor_polygon_xy):
            if polygon is not None:
                half = np.maximum(half, np.abs(np.asarray(polygon)).max(axis=0))
        return float(half[0]), float(half[1])


def _boxes_mesh(boxes, hulls=()):
    import trimesh

    meshes = []
    for centre, half in boxes:
        box = trimesh.creation.box(extents=2 * np.asarray(half))
        box.apply_translation(centre)
        meshes.append(box)
    meshes += [trimesh.convex.convex_hull(points) for points in hulls]
    mesh = trimesh.util.concatenate(meshes)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _wall_boxes(inner, wall):
    """Floor + four walls of a plain box bin, as (centre, half extents)."""
    length, width, depth = inner
    half_x, half_y = length / 2 + wall, width / 2 + wall
    floor = ((0.0, 0.0, -FLOOR_THICKNESS / 2), (half_x, half_y, FLOOR_THICKNESS / 2))
    z_mid, z_half = (depth - FLOOR_THICKNESS) / 2, (depth + FLOOR_THICKNESS) / 2
    walls = [((sign * (length / 2 + wall / 2), 0.0, z_mid), (wall / 2, half_y, z_half)) for sign in (-1, 1)]
    walls += [((0.0, sign * (width / 2 + wall / 2), z_mid), (length / 2, wall / 2, z_half)) for sign in (-1, 1)]
    return [floor] + walls


def _collision_boxes(inner):
    """Thick floor and walls sharing the inner faces of the visual bin (extra thickness goes outward)."""
    length, width, depth = inner
    t = COLLISION_THICKNESS
    half_x, half_y = length / 2 + t, width / 2 + t
    height = depth + 0.05  # a little above the rim so a part resting on the rim edge stays in
    boxes = [((0.0, 0.0, -t / 2), (half_x, half_y, t / 2))]
    boxes += [((sign * (length / 2 + t / 2), 0.0, height / 2 - t / 2), (t / 2, half_y, height / 2 + t / 2))
              for sign in (-1, 1)]
    boxes += [((0.0, sign * (width / 2 + t / 2), height / 2 - t / 2), (half_x, t / 2, height / 2 + t / 2))
              for sign in (-1, 1)]
    return boxes


def _lattice_walls(inner, wall, bar=0.02, gap=0.05):
    """Walls made of vertical and horizontal bars with gaps (a wire-mesh / lattice box)."""
    length, width, depth = inner
    boxes = [((0.0, 0.0, -FLOOR_THICKNESS / 2), (length / 2 + wall, width / 2 + wall, FLOOR_THICKNESS / 2))]
    for axis, span, offset in ((0, width, length / 2 + wall / 2), (1, length, width / 2 + wall / 2)):
        for sign in (-1, 1):
            # horizontal bars at the bottom, the middle and the rim
            for z in (bar / 2, depth / 2, depth - bar / 2):
                centre = [0.0, 0.0, z]
                centre[axis] = sign * offset
                half = [0.0, 0.0, bar / 2]
                half[axis], half[1 - axis] = wall / 2, span / 2 + wall
                boxes.append((tuple(centre), tuple(half)))
            for s in np.arange(-span / 2, span / 2 + 1e-9, bar + gap):
                centre = [0.0, 0.0, depth / 2]
                centre[axis], centre[1 - axis] = sign * offset, float(s)
                half = [0.0, 0.0, depth / 2]
                half[axis], half[1 - axis] = wall / 2, bar / 2
                boxes.append((tuple(centre), tuple(half)))
    return boxes


def _dent_hull(inner, depth_in=0.05):
    """A pyramid pressed into the +y wall: the dent of a damaged bin (convex, visual and collision)."""
    length, width, depth = inner
    y = width / 2
    base = [(x, y + 0.001, z) for x in (-0.12, 0.12) for z in (depth * 0.3, depth * 0.9)]
    apex = [(0.0, y - depth_in, depth * 0.6)]
    return np.asarray(base + apex, dtype=np.float64)


def _holed_walls(inner, wall):
    """Plain walls, but the -x wall has a rectangular hole and the +y wall a broken rim notch."""
    length, width, depth = inner
    boxes = [box for i, box in enumerate(_wall_boxes(inner, wall)) if i not in (1, 4)]
    x = -(length / 2 + wall / 2)
    hole_y, hole_z = (-0.08, 0.08), (depth * 0.35, depth * 0.7)
    y0, y1 = -(width / 2 + wall), width / 2 + wall
    z0, z1 = -FLOOR_THICKNESS, depth
    for (ya, yb, za, zb) in ((y0, hole_y[0], z0, z1), (hole_y[1], y1, z0, z1),
                             (hole_y[0], hole_y[1], z0, hole_z[0]), (hole_y[0], hole_y[1], hole_z[1], z1)):
        boxes.append(((x, (ya + yb) / 2, (za + zb) / 2), (wall / 2, (yb - ya) / 2, (zb - za) / 2)))
    y = width / 2 + wall / 2
    notch = (-0.1, 0.1, depth * 0.8)
    for (xa, xb, zb) in ((-length / 2, notch[0], depth), (notch[1], length / 2, depth), (notch[0], notch[1], notch[2])):
        boxes.append((((xa + xb) / 2, y, (z0 + zb) / 2), ((xb - xa) / 2, wall / 2, (zb - z0) / 2)))
    return boxes


@dataclass(frozen=True)
class _BinSpec:
    inner: tuple
    wall: float
    style: str
    description: str


_BUILTIN = {
    "paper_small": _BinSpec((0.9, 0.7, 0.6), 0.03, "plain", "the paper's smallest bin, 0.9 x 0.7 x 0.6 m"),
    "paper_large": _BinSpec((1.2, 1.0, 0.9), 0.04, "plain", "the paper's largest bin, 1.2 x 1.0 x 0.9 m"),
    "euro_quarter": _BinSpec((0.56, 0.36, 0.28), 0.02, "plain", "quarter Euro-pallet box, 600 x 400 mm outside"),
    "euro_eighth": _BinSpec((0.36, 0.26, 0.2), 0.02, "plain", "eighth Euro-pallet box, 400 x 300 mm outside"),
    "flat_tub": _BinSpec((0.76, 0.56, 0.15), 0.02, "plain", "half-pallet flat tub, 800 x 600 x 170 mm"),
    "lattice_box": _BinSpec((0.76, 0.56, 0.4), 0.015, "lattice", "lattice (wire-mesh) box with barred walls"),
    "dented_quarter": _BinSpec((0.56, 0.36, 0.28), 0.02, "dented", "quarter Euro box with a dented wall"),
    "holed_quarter": _BinSpec((0.56, 0.36, 0.28), 0.02, "holed", "quarter Euro box with a holed wall and a broken rim"),
}


def list_bins() -> dict[str, str]:
    """Built-in bin names -> one-line description."""
    return {name: spec.description for name, spec in _BUILTIN.items()}


def builtin_bin(name: str) -> Bin:
    """A built-in bin by name (see list_bins())."""
    if name not in _BUILTIN:
        raise InputError(f"unknown bin {name!r}; choose from: {', '.join(_BUILTIN)}, or give a mesh file (STL/OBJ/PLY)")
    spec = _BUILTIN[name]
    inner, wall = spec.inner, spec.wall
    hulls = ()
    if spec.style == "lattice":
        visual = _lattice_walls(inner, wall)
    elif spec.style == "holed":
        visual = _holed_walls(inner, wall)
    else:
        visual = _wall_boxes(inner, wall)
    if spec.style == "dented":
        hulls = (_dent_hull(inner),)
    vertices, faces = _boxes_mesh(visual, hulls)
    collision = visual if spec.style == "holed" else _collision_boxes(inner)
    return Bin(name=name, inner_size=tuple(inner), vertices=vertices, faces=faces,
               collision_boxes=tuple(collision), collision_hulls=hulls,
               outer_half_xy=(inner[0] / 2 + wall, inner[1] / 2 + wall),
               params={"inner_size": list(inner), "wall": wall, "style": spec.style})


# --- user bin meshes ------------------------------------------------------------------------------------

def _opening_direction(mesh) -> np.ndarray:
    """Unit axis (+-x, +-y, +-z) out of which the bin opens: rays cast inward from that side travel
    farthest before they hit the mesh (they reach the floor instead of an outer bottom face)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    low, high = mesh.bounds
    centre, extents = (low + high) / 2, high - low
    best, best_depth = None, -1.0
    grid = np.linspace(-0.3, 0.3, 7)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for sign in (1, -1):
            origins = np.zeros((len(grid) ** 2, 3))
            a, b = np.meshgrid(grid, grid)
            origins[:, others[0]] = centre[others[0]] + a.ravel() * extents[others[0]]
            origins[:, others[1]] = centre[others[1]] + b.ravel() * extents[others[1]]
            origins[:, axis] = centre[axis] + sign * (extents[axis] / 2 + 0.01)
            direction = np.zeros(3)
            direction[axis] = -sign
            rays = np.hstack([origins, np.tile(direction, (len(origins), 1))]).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            depth = float(np.median(np.where(np.isfinite(hit), hit, 0.0)) / extents[axis])
            if depth > best_depth:
                best_depth, best = depth, direction * -1
    return best


def _rotation_to_z(direction: np.ndarray) -> np.ndarray:
    """(4, 4) rotation taking the axis-aligned unit `direction` to +z."""
    import trimesh

    if np.allclose(direction, [0, 0, 1]):
        return np.eye(4)
    if np.allclose(direction, [0, 0, -1]):
        return trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0])
    axis = np.cross(direction, [0, 0, 1])
    return trimesh.transformations.rotation_matrix(np.pi / 2, axis)


#: A mesh bin's inside outlines are measured by casting rays outward from the centre this far below the
#: rim and above the floor (metres): at the rim or floor exactly, rays graze the rim top or floor faces.
OUTLINE_BELOW_RIM = 0.003
OUTLINE_ABOVE_FLOOR = 0.003
OUTLINE_RAYS = 96


def _star_outline(scene, z: float, outer_half) -> np.ndarray:
    """(OUTLINE_RAYS, 2) counter-clockwise XY where horizontal rays from (0, 0, z) first meet the mesh
    (an open side reaches the outer footprint): the inside outline of a star-shaped bin at height z."""
    import open3d as o3d

    angles = np.linspace(0, 2 * np.pi, OUTLINE_RAYS, endpoint=False)
    directions = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    rays = np.hstack([np.tile([0.0, 0.0, z], (len(angles), 1)), directions]).astype(np.float32)
    reach = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    with np.errstate(divide="ignore"):
        to_box = np.minimum(np.abs(outer_half[0] / directions[:, 0]), np.abs(outer_half[1] / directions[:, 1]))
    reach = np.where(np.isfinite(reach), reach, to_box)
    return directions[:, :2] * reach[:, None]


def load_bin(path: str | Path, *, units: str = "m") -> Bin:
    """A user's bin mesh (STL/OBJ/PLY), open or closed, y-up or z-up.

    The opening is found by ray casting and turned to +z; the inner floor (found by casting down at the
    centre) is put at z = 0 and the bin centred. Collision: the mesh as a static concave shape, plus a
    thick floor box below z = 0 and thick boxes around the outside, so thin parts cannot tunnel out.
    """
    import open3d as o3d

    from binseg.simulation.workpieces import _check_units, _load_mesh, _units_hint

    scale = _check_units(units)
    mesh = _load_mesh(path, "bin")
    mesh.apply_scale(scale)
    largest = float(mesh.extents.max())
    if not 0.1 <= largest <= 5.0:
        raise InputError(f"bin {path} read as {largest:.4g} m across in {units}, which is not a plausible bin size "
                         f"(0.1 m to 5 m){_units_hint(largest / scale, 0.1, 5.0)}")
    mesh.apply_transform(_rotation_to_z(_opening_direction(mesh)))
    low, high = mesh.bounds
    mesh.apply_translation([-(low[0] + high[0]) / 2, -(low[1] + high[1]) / 2, -low[2]])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    height = float(mesh.extents[2])
    offsets = np.array([[x, y] for x in (-0.1, 0, 0.1) for y in (-0.1, 0, 0.1)]) * mesh.extents[:2]
    rays = np.hstack([offsets, np.full((9, 1), height + 0.01), np.tile([0, 0, -1], (9, 1))]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    if not np.isfinite(hit).any():
        raise InputError(f"bin {path} has no floor under its centre; give a bin mesh with a bottom")
    floor_z = height + 0.01 - float(np.median(hit[np.isfinite(hit)]))
    depth = height - floor_z
    if depth < 0.2 * height or depth < 0.02:
        raise InputError(f"bin {path} must be open on one side, got an inside only {depth * 1000:.0f} mm deep "
                         f"of {height * 1000:.0f} mm; is it a closed box?")
    mesh.apply_translation([0, 0, -floor_z])
    # Inner half sizes: cast horizontally from the centre at mid depth.
    mid = depth / 2
    directions = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=np.float32)
    rays = np.hstack([np.tile([0, 0, mid], (4, 1)), directions]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    reach = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    outer = mesh.extents[:2] / 2
    reach = np.where(np.isfinite(reach), reach, np.repeat(outer, 2))
    inner = (float(2 * min(reach[0], reach[1])), float(2 * min(reach[2], reach[3])), float(depth))
    rim_polygon = _star_outline(scene, depth - OUTLINE_BELOW_RIM, outer)
    floor_polygon = _star_outline(scene, OUTLINE_ABOVE_FLOOR, outer)
    low, high = mesh.bounds
    t = COLLISION_THICKNESS
    boxes = [((0.0, 0.0, -t / 2), (outer[0] + t, outer[1] + t, t / 2))]
    boxes += [((s * (outer[0] + t / 2), 0.0, depth / 2), (t / 2, outer[1] + t, depth / 2 + t)) for s in (-1, 1)]
    boxes += [((0.0, s * (outer[1] + t / 2), depth / 2), (outer[0] + t, t / 2, depth / 2 + t)) for s in (-1, 1)]
    return Bin(name=Path(path).stem, inner_size=inner, vertices=np.asarray(mesh.vertices, np.float64),
               faces=np.asarray(mesh.faces, np.int64), collision_boxes=tuple(boxes),
               collision_mesh=(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)),
               ground_z=float(low[2]), outer_half_xy=(float(outer[0]), float(outer[1])),
               params={"file": str(path), "units": units, "inner_size": list(inner)},
               rim_polygon_xy=rim_polygon, floor_polygon_xy=floor_polygon)


def resolve_bin(spec: str | Path | Bin, *, units: str = "m") -> Bin:
    """A Bin from a built-in name or a mesh file path."""
    if isinstance(spec, Bin):
        return spec
    text = str(spec)
    if text in _BUILTIN:
        return builtin_bin(text)
    if Path(text).suffix or Path(text).exists():
        return load_bin(text, units=units)
    return builtin_bin(text)
