"""What stands around the bin in a randomized cell: the room floor, the support the bin stands on (floor,
pallet, table, conveyor), neighbouring bins with their contents, clutter, and a robot gripper over the bin.

Everything here is static and seen only by the sensor (no physics), in the world frame (metres, z up, the
room floor at z = 0). Each function returns a list of SceneMesh; every one is labelled background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from binseg.types import SEMANTIC_CLASSES

_SEMANTIC_ID = {name: value for value, name in SEMANTIC_CLASSES.items()}
SEMANTIC_FLOOR, SEMANTIC_NEIGHBOUR, SEMANTIC_CLUTTER, SEMANTIC_ROBOT = (
    _SEMANTIC_ID[name] for name in ("floor", "neighbour bin", "clutter", "robot"))
SUPPORTS = ("floor", "pallet", "table", "conveyor")
#: Euro pallet: 1.2 x 0.8 m deck, 0.144 m high.
PALLET_SIZE, PALLET_HEIGHT = (1.2, 0.8), 0.144


@dataclass(frozen=True, eq=False)
class SceneMesh:
    """vertices (V, 3) float64 world metres, faces (F, 3) int64, semantic id, and a short name."""

    vertices: np.ndarray
    faces: np.ndarray
    semantic: int
    name: str = ""


@dataclass(frozen=True, eq=False)
class Support:
    """The surface the bin stands on. top_z : metres; half_xy : half size of its top, metres, in the support
    frame (the bin's yaw, centred at the world origin); yaw_deg : degrees; meshes : what the sensor sees."""

    kind: str
    top_z: float
    half_xy: tuple[float, float]
    yaw_deg: float
    meshes: tuple

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) support-frame XY -> world XY."""
        yaw = math.radians(self.yaw_deg)
        rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return np.asarray(xy, dtype=np.float64) @ rotation.T

    def top_outline_xy(self) -> np.ndarray:
        """(4, 2) world XY corners of the top, counter-clockwise."""
        hx, hy = self.half_xy
        return self.to_world(np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]]))


def yaw_pose(yaw_deg: float, translation) -> np.ndarray:
    """(4, 4) float64 rotation about z by yaw_deg, then translation (3,)."""
    yaw = math.radians(yaw_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = translation
    return pose


def _box(centre, extents, pose=None) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    vertices = np.asarray(box.vertices, np.float64)
    if pose is not None:
        vertices = vertices @ pose[:3, :3].T + pose[:3, 3]
    return vertices, np.asarray(box.faces, np.int64)


def _merge(parts) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def room_floor(size: float = 8.0) -> SceneMesh:
    vertices = np.array([[-size, -size, 0], [size, -size, 0], [size, size, 0], [-size, size, 0]], dtype=np.float64)
    return SceneMesh(vertices, np.array([[0, 1, 2], [0, 2, 3]], np.int64), SEMANTIC_FLOOR, "room floor")


def build_support(kind: str, *, height: float, bin_half_xy, yaw_deg: float, rng: np.random.Generator) -> Support:
    """The support of `kind` with its top at `height` metres, large enough for a bin of outer half size
    bin_half_xy (metres) standing in its middle. rng draws the table's margins and the conveyor's length."""
    pose = yaw_pose(yaw_deg, (0.0, 0.0, 0.0))
    bx, by = bin_half_xy
    if kind == "floor":
        return Support("floor", 0.0, (bx + 1.0, by + 1.0), yaw_deg, ())
    if kind == "table":
        hx, hy = bx + rng.uniform(0.05, 0.5), by + rng.uniform(0.05, 0.5)
        thickness, leg = 0.04, 0.05
        parts = [_box((0, 0, height - thickness / 2), (2 * hx, 2 * hy, thickness), pose)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(_box((sx * (hx - 0.03 - leg / 2), sy * (hy - 0.03 - leg / 2), (height - thickness) / 2),
                                  (leg, leg, height - thickness), pose))
        return Support("table", height, (hx, hy), yaw_deg, (SceneMesh(*_merge(parts), SEMANTIC_FLOOR, "table"),))
    if kind == "pallet":
        hx, hy = max(PALLET_SIZE[0] / 2, bx + 0.02), max(PALLET_SIZE[1] / 2, by + 0.02)
        layers = max(1, int(round(height / PALLET_HEIGHT)))
        parts = []
        for layer in range(layers):
            z0 = layer * PALLET_HEIGHT
            for y in np.linspace(-hy + 0.0725, hy - 0.0725, 5):               # top deck boards
                parts.append(_box((0, y, z0 + PALLET_HEIGHT - 0.011), (2 * hx, 0.145 if abs(y) > 1e-6 else 0.1, 0.022), pose))
            for y in (-hy + 0.05, 0.0, hy - 0.05):
                parts.append(_box((0, y, z0 + 0.111), (2 * hx, 0.1, 0.022), pose))   # stringer boards
                parts.append(_box((0, y, z0 + 0.011), (2 * hx, 0.1, 0.022), pose))   # bottom boards
                for x in (-hx + 0.05, 0.0, hx - 0.05):
                    parts.append(_box((x, y, z0 + 0.061), (0.1, 0.1, 0.078), pose))  # blocks
        return Support("pallet", layers * PALLET_HEIGHT, (hx, hy), yaw_deg,
                       (SceneMesh(*_merge(parts), SEMANTIC_FLOOR, "pallet"),))
    if kind == "conveyor":
        hx, hy = max(bx + 0.3, rng.uniform(0.75, 1.5)), by + rng.uniform(0.03, 0.15)
        belt, rail = 0.08, rng.uniform(0.0, 0.06)
        parts = [_box((0, 0, height - belt / 2), (2 * hx, 2 * hy, belt), pose)]
        for sy in (-1, 1):
            parts.append(_box((0, sy * (hy + 0.025), height - belt / 2 + rail / 2), (2 * hx, 0.05, belt + rail), pose))
            for x in np.linspace(-hx + 0.1, hx - 0.1, 3):
                parts.append(_box((x, sy * (hy - 0.05), (height - belt) / 2), (0.06, 0.06, height - belt), pose))
        return Support("conveyor", height, (hx, hy), yaw_deg, (SceneMesh(*_merge(parts), SEMANTIC_FLOOR, "conveyor"),))
    raise ValueError(f"unknown support {kind!r}")


def place_neighbours(bins: list, *, main_half_xy, support: Support, rng: np.random.Generator) -> tuple[list, list]:
    """Stand each procedural Bin of `bins` beside the main bin (one per side, in random order), on the
    support where it fits on its top, else on the room floor clear of the support; a few flat boxes
    lie on some neighbours' floors. Returns (SceneMeshes, records for the scan's metadata)."""
    sides = rng.permutation(4)
    meshes, records = [], []
    for neighbour, side in zip(bins, sides):
        axis, sign = divmod(int(side), 2)
        sign = 1 if sign else -1
        half = np.asarray(neighbour.outer_half_xy)
        gap = rng.uniform(0.04, 0.25)
        along = main_half_xy[axis] + gap + half[axis]
        centre = np.zeros(2)
        centre[axis] = sign * along
        centre[1 - axis] = rng.uniform(-0.5, 0.5) * max(main_half_xy[1 - axis] - half[1 - axis], 0.0)
        on_support = support.kind != "floor" and abs(centre[axis]) + half[axis] <= support.half_xy[axis] \
            and abs(centre[1 - axis]) + half[1 - axis] <= support.half_xy[1 - axis]
        if support.kind != "floor" and not on_support:  # stand on the floor, beyond the support's edge
            centre[axis] = sign * max(along, support.half_xy[axis] + 0.05 + half[axis])
        base_z = support.top_z if on_support or support.kind == "floor" else 0.0
        yaw = support.yaw_deg + rng.uniform(-4, 4)
        world_xy = support.to_world(centre[None])[0]
        pose = yaw_pose(yaw, (world_xy[0], world_xy[1], base_z - neighbour.ground_z))
        meshes.append(SceneMesh(neighbour.vertices @ pose[:3, :3].T + pose[:3, 3], neighbour.faces,
                                SEMANTIC_NEIGHBOUR, "neighbour bin"))
        num_boxes = int(rng.integers(0, 6)) if rng.random() < 0.6 else 0
        contents = _boxes_in(neighbour, num_boxes, rng)
        if contents:
            vertices, faces = _merge(contents)
            meshes.append(SceneMesh(vertices @ pose[:3, :3].T + pose[:3, 3], faces, SEMANTIC_NEIGHBOUR, "neighbour contents"))
        records.append({"side": ["-x", "+x", "-y", "+y"][int(side)], "inner_size": list(neighbour.inner_size),
                        "on": "support" if on_support or support.kind == "floor" else "floor",
                        "num_boxes": len(contents), "T_world_from_bin": pose.round(9).tolist()})
    return meshes, records


def _boxes_in(bin, count: int, rng: np.random.Generator) -> list:
    """Flat boxes lying on a bin's floor, one per cell of a 3 x 2 grid (no overlaps)."""
    length, width, _ = bin.inner_size
    cells = [(ix, iy) for ix in range(3) for iy in range(2)]
    parts = []
    for ix, iy in [cells[k] for k in rng.permutation(len(cells))[:count]]:
        size = (rng.uniform(0.3, 0.9) * length / 3, rng.uniform(0.3, 0.9) * width / 2, rng.uniform(0.01, 0.06))
        centre = ((ix - 1) * length / 3, (iy - 0.5) * width / 2, size[2] / 2)
        parts.append(_box(centre, size))
    return parts


def place_clutter(count: int, *, support: Support, keep_out: list, rng: np.random.Generator) -> list:
    """Up to `count` boxes and cylinders standing on the support's top (world frame), clear of the circles
    keep_out [(world xy (2,), radius)], e.g. the bins. Fewer when there is no room."""
    import trimesh

    meshes = []
    taken = list(keep_out)
    hx, hy = support.half_xy
    for _ in range(count):
        for _ in range(30):
            is_box = rng.random() < 0.5
            if is_box:
                extents = rng.uniform([0.03, 0.03, 0.02], [0.25, 0.2, 0.3])
                radius = float(np.hypot(extents[0], extents[1]) / 2)
            else:
                radius, height = rng.uniform(0.02, 0.1), rng.uniform(0.03, 0.3)
            local = rng.uniform([-hx + radius, -hy + radius], [hx - radius, hy - radius]) if hx > radius and hy > radius \
                else np.zeros(2)
            xy = support.to_world(local[None])[0]
            if all(np.linalg.norm(xy - c) > radius + r + 0.01 for c, r in taken):
                break
        else:
            continue
        if is_box:
            mesh = trimesh.creation.box(extents=extents)
            mesh.apply_translation([0, 0, extents[2] / 2])
        else:
            mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=24)
            mesh.apply_translation([0, 0, height / 2])
        pose = yaw_pose(rng.uniform(0, 360), (xy[0], xy[1], support.top_z))
        meshes.append(SceneMesh(np.asarray(mesh.vertices) @ pose[:3, :3].T + pose[:3, 3], np.asarray(mesh.faces, np.int64),
                                SEMANTIC_CLUTTER, "clutter"))
        taken.append((xy, radius))
    return meshes


def robot_gripper(*, tip_xyz, azimuth_deg: float, elevation_deg: float, rng: np.random.Generator) -> SceneMesh:
    """A parallel gripper pointing down with its finger tips at tip_xyz (world), on a wrist and a forearm
    that leaves toward azimuth_deg, rising at elevation_deg: the part of a robot arm a sensor sees."""
    import trimesh

    tip = np.asarray(tip_xyz, dtype=np.float64)
    opening = rng.uniform(0.03, 0.1)
    finger = (0.015, 0.02, 0.07)
    parts = []
    for sign in (-1, 1):
        box = trimesh.creation.box(extents=finger)
        box.apply_translation(tip + [sign * opening / 2, 0, finger[2] / 2])
        parts.append(box)
    palm = trimesh.creation.box(extents=(opening + 0.05, 0.06, 0.04))
    palm.apply_translation(tip + [0, 0, finger[2] + 0.02])
    parts.append(palm)
    wrist_bottom = tip + [0, 0, finger[2] + 0.04]
    wrist_top = wrist_bottom + [0, 0, rng.uniform(0.08, 0.2)]
    parts.append(trimesh.creation.cylinder(radius=0.045, segment=[wrist_bottom, wrist_top], sections=24))
    azimuth, elevation = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = np.array([math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                          math.sin(elevation)])
    elbow = wrist_top + rng.uniform(0.4, 0.8) * direction
    parts.append(trimesh.creation.cylinder(radius=0.06, segment=[wrist_top, elbow], sections=24))
    parts.append(trimesh.creation.icosphere(subdivisions=2, radius=0.07).apply_translation(elbow))
    mesh = trimesh.util.concatenate(parts)
    return SceneMesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), SEMANTIC_ROBOT, "robot")
