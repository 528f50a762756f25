"""Procedural bin-cell clouds with exactly known geometry, for the localization tests and benchmark.

A scene is a height field z(x, y) (world frame, metres, z up): a table, a tote on it (rounded-rectangle rim,
sloped walls, a flat rim band, a floor tilted by a shear), boxes for parts, optionally a neighbouring
closed box; sampled like a sensor looking from a camera position (points hidden from the camera by the
height field are dropped, so a tilted camera casts the shadows a real one does), with noise, holes and
stray points. The truth (floor plane, rim and floor outlines) is known in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ToteScene:
    """Parameters of one procedural scene; lengths in metres, angles in degrees.

    inner_half_xy : half length and width of the interior outline at rim level.
    depth : rim height above the floor (at the tote centre).
    draft_deg : wall slope from vertical; the floor outline is the rim outline inset by depth * tan(draft).
    corner_radius : radius of the rim outline's rounded corners.
    rim_width : width of the flat rim band outside the interior outline.
    floor_tilt_deg : (about x, about y) tilt of the whole tote as a shear z += gx * x + gy * y.
    yaw_deg, centre_xy : rotation about z and position of the tote.
    table_drop : how far the table top lies below the tote floor (floor thickness and feet).
    table_half_xy : half size of the table around the tote centre; beyond it the room floor is room_drop lower.
    has_bin : False = the parts lie on the table (a flat work surface).
    num_parts, part_size : boxes dropped on the floor (axis-aligned in the tote frame).
    neighbour : a closed box of this (half x, half y, height) beside the tote, or None.
    camera_offset_xy, camera_height : camera position relative to the tote centre; points it cannot see are dropped.
    spacing : sample spacing on the ground, metres. noise : z noise sigma, metres.
    hole_fraction : fraction of points removed in random blobs. stray_fraction, stray_range : stray points.
    """

    inner_half_xy: tuple[float, float] = (0.28, 0.18)
    depth: float = 0.2
    draft_deg: float = 10.0
    corner_radius: float = 0.03
    rim_width: float = 0.025
    floor_tilt_deg: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    centre_xy: tuple[float, float] = (0.0, 0.0)
    table_drop: float = 0.03
    table_half_xy: tuple[float, float] = (0.6, 0.45)
    room_drop: float = 0.7
    has_bin: bool = True
    num_parts: int = 6
    part_size: tuple[float, float] = (0.03, 0.08)
    neighbour: tuple[float, float, float] | None = None
    camera_offset_xy: tuple[float, float] = (0.0, 0.0)
    camera_height: float = 1.2
    spacing: float = 0.003
    noise: float = 0.0005
    hole_fraction: float = 0.02
    stray_fraction: float = 0.0
    stray_range: float = 20.0
    seed: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def gradient(self) -> tuple[float, float]:
        return (float(np.tan(np.radians(self.floor_tilt_deg[1]))), float(np.tan(np.radians(self.floor_tilt_deg[0]))))

    def floor_plane(self) -> np.ndarray:
        """(4,) float64 (a, b, c, d), unit normal up: the tote floor (or the table when has_bin is False)."""
        gx, gy = self.gradient
        z0 = 0.0 if self.has_bin else -self.table_drop
        cx, cy = self.centre_xy
        # z = gx (x - cx) + gy (y - cy) + z0  ->  -gx x - gy y + z + (gx cx + gy cy - z0) = 0
        plane = np.array([-gx, -gy, 1.0, gx * cx + gy * cy - z0])
        return plane / np.linalg.norm(plane[:3])

    def rim_polygon(self, num: int = 64) -> np.ndarray:
        """(V, 2) float64 CCW interior outline at rim level, world XY."""
        return self._to_world(_rounded_rectangle(self.inner_half_xy, self.corner_radius, num))

    def floor_polygon(self, num: int = 64) -> np.ndarray:
        """(V, 2) float64 CCW floor outline (the rim outline inset by depth * tan(draft))."""
        inset = self.depth * np.tan(np.radians(self.draft_deg))
        half = (self.inner_half_xy[0] - inset, self.inner_half_xy[1] - inset)
        return self._to_world(_rounded_rectangle(half, max(self.corner_radius - inset, 0.0), num))

    def _to_world(self, local_xy: np.ndarray) -> np.ndarray:
        yaw = np.radians(self.yaw_deg)
        rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        return local_xy @ rotation.T + np.asarray(self.centre_xy)

    def _to_local(self, xy: np.ndarray) -> np.ndarray:
        yaw = np.radians(self.yaw_deg)
        rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        return (xy - np.asarray(self.centre_xy)) @ rotation


def _rounded_rectangle(half_xy, radius: float, num: int) -> np.ndarray:
    hx, hy = half_xy
    radius = min(radius, hx, hy)
    corners = [(hx - radius, hy - radius, 0.0), (-hx + radius, hy - radius, 90.0),
               (-hx + radius, -hy + radius, 180.0), (hx - radius, -hy + radius, 270.0)]
    per = max(num // 4, 2)
    points = []
    for cx, cy, start in corners:
        angles = np.radians(start + np.linspace(0.0, 90.0, per))
        points.append(np.column_stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)]))
    return np.concatenate(points)


def _rounded_box_distance(local_xy: np.ndarray, half_xy, radius: float) -> np.ndarray:
    """Signed distance (negative inside) to a rounded rectangle centred at the origin."""
    radius = min(radius, *half_xy)
    q = np.abs(local_xy) - (np.asarray(half_xy) - radius)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.maximum(q[:, 0], q[:, 1]), 0.0)
    return outside + inside - radius


def _parts(scene: ToteScene, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(centre_local (2,), half (2,), height) boxes on the floor, inside the floor outline."""
    inset = scene.depth * np.tan(np.radians(scene.draft_deg)) if scene.has_bin else 0.0
    limit = np.asarray(scene.inner_half_xy) - inset
    parts = []
    for _ in range(scene.num_parts):
        half = rng.uniform(scene.part_size[0], scene.part_size[1], 2) / 2
        centre = rng.uniform(-(limit - half), limit - half)
        parts.append((centre, half, float(rng.uniform(0.01, min(0.6 * scene.depth, 0.08)) if scene.has_bin
                                          else rng.uniform(0.01, 0.06))))
    return parts


def scene_height(scene: ToteScene, xy: np.ndarray, parts) -> np.ndarray:
    """(N,) float64 height of the scene surface at (N, 2) world XY."""
    gx, gy = scene.gradient
    local = scene._to_local(xy)
    shear = gx * (xy[:, 0] - scene.centre_xy[0]) + gy * (xy[:, 1] - scene.centre_xy[1])
    on_table = np.all(np.abs(local) <= np.asarray(scene.table_half_xy), axis=1)
    table_z = -scene.table_drop if scene.has_bin else -scene.table_drop + 0.0
    z = np.where(on_table, table_z, table_z - scene.room_drop)
    if scene.has_bin:
        tan = np.tan(np.radians(scene.draft_deg))
        distance = _rounded_box_distance(local, scene.inner_half_xy, scene.corner_radius)  # < 0 inside the rim
        wall = scene.depth + distance / tan if tan > 0 else np.where(distance < 0, -np.inf, scene.depth)
        interior_z = np.clip(wall, 0.0, scene.depth)
        z = np.where(distance <= scene.rim_width, np.where(distance <= 0, interior_z, scene.depth), z)
        z = np.where(distance <= scene.rim_width, z + shear, z)
    base = 0.0 if scene.has_bin else table_z
    for centre, half, height in parts:
        inside = np.all(np.abs(local - centre) <= half, axis=1)
        z = np.where(inside, np.maximum(z, base + height + (shear if scene.has_bin else 0.0)), z)
    if scene.neighbour is not None:
        nx, ny, height = scene.neighbour
        offset = np.array([scene.inner_half_xy[0] + scene.rim_width + 0.03 + nx, 0.0])
        inside = np.all(np.abs(local - offset) <= np.array([nx, ny]), axis=1)
        z = np.where(inside, table_z + height, z)
    return z


def _visible(scene: ToteScene, points: np.ndarray, parts, steps: int = 24) -> np.ndarray:
    """(N,) bool: the straight line from each point to the camera stays above the height field."""
    camera = np.array([*(np.asarray(scene.centre_xy) + scene.camera_offset_xy), scene.camera_height])
    top = scene.depth + 0.12
    to_camera = camera - points
    # Only the part of the ray below the highest surface can be blocked.
    t_max = np.clip((top - points[:, 2]) / np.maximum(to_camera[:, 2], 1e-6), 0.0, 1.0)
    visible = np.ones(len(points), dtype=bool)
    for k in range(1, steps + 1):
        t = t_max * k / steps
        probe = points + to_camera * t[:, None]
        visible &= scene_height(scene, probe[:, :2], parts) <= probe[:, 2] + 1e-3
    return visible


def make_tote_scene(scene: ToteScene) -> np.ndarray:
    """(N, 3) float32 points, metres, world z up, NaN rows for holes (as organized sensor clouds hold)."""
    rng = np.random.default_rng(scene.seed)
    parts = _parts(scene, rng)
    half = np.asarray(scene.table_half_xy) + 0.15
    reach = np.hypot(*half)
    axis = np.arange(-reach, reach, scene.spacing)
    grid_x, grid_y = np.meshgrid(axis, axis)
    local = np.column_stack([grid_x.ravel(), grid_y.ravel()])
    local = local[np.all(np.abs(local) <= half, axis=1)]
    local += rng.uniform(-0.4, 0.4, local.shape) * scene.spacing
    xy = scene._to_world(local)
    z = scene_height(scene, xy, parts)
    points = np.column_stack([xy, z])
    points = points[_visible(scene, points, parts)]
    points[:, 2] += rng.normal(0.0, scene.noise, len(points))
    if scene.hole_fraction > 0:
        num_blobs = max(1, int(scene.hole_fraction * 200))
        centres = points[rng.integers(0, len(points), num_blobs), :2]
        radius = np.sqrt(scene.hole_fraction * (2 * half[0]) * (2 * half[1]) / num_blobs / np.pi)
        from scipy.spatial import cKDTree

        hit = cKDTree(centres).query(points[:, :2], distance_upper_bound=radius)[0] < radius
        points[hit] = np.nan
    if scene.stray_fraction > 0:
        num_stray = int(round(scene.stray_fraction * len(points)))
        index = rng.choice(len(points), num_stray, replace=False)
        direction = rng.normal(size=(num_stray, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        points[index] = points[index] + direction * rng.uniform(0.5, scene.stray_range, (num_stray, 1))
    return points.astype(np.float32)


def bin_truth(scene: ToteScene) -> dict:
    """The truth record in the layout the simulator writes under "bin_truth"."""
    plane = scene.floor_plane()
    return {
        "kind": "bin" if scene.has_bin else "flat_surface",
        "floor_plane": plane.tolist(),
        "inner_rim_polygon_xy": scene.rim_polygon().tolist() if scene.has_bin else None,
        "inner_floor_polygon_xy": scene.floor_polygon().tolist() if scene.has_bin else None,
        "rim_z": float(scene.depth) if scene.has_bin else -scene.table_drop,
        "floor_z": 0.0 if scene.has_bin else -scene.table_drop,
    }


def random_tote_scene(seed: int, **overrides) -> ToteScene:
    """A varied scene drawn from the seed: tote size, depth, draft, corners, tilt, yaw, parts, camera offset."""
    rng = np.random.default_rng(seed)
    half = (float(rng.uniform(0.15, 0.4)), float(rng.uniform(0.12, 0.3)))
    depth = float(rng.uniform(0.08, 0.35))
    params = dict(
        inner_half_xy=half, depth=depth, draft_deg=float(rng.uniform(0.0, 20.0)),
        corner_radius=float(rng.uniform(0.0, 0.06)), rim_width=float(rng.uniform(0.012, 0.04)),
        floor_tilt_deg=(float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3))), yaw_deg=float(rng.uniform(-30, 30)),
        centre_xy=(float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1))),
        table_drop=float(rng.uniform(0.01, 0.06)),
        table_half_xy=(half[0] + float(rng.uniform(0.08, 0.3)), half[1] + float(rng.uniform(0.08, 0.3))),
        num_parts=int(rng.integers(0, 12)),
        neighbour=(0.12, 0.15, float(rng.uniform(0.1, 0.4))) if rng.random() < 0.4 else None,
        camera_offset_xy=(float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3))),
        camera_height=float(rng.uniform(0.8, 2.0)), spacing=0.004, noise=float(rng.uniform(0.0003, 0.0015)),
        hole_fraction=float(rng.uniform(0.0, 0.04)), seed=seed)
    params.update(overrides)
    return ToteScene(**params)


def _densify(polygon: np.ndarray, step: float) -> np.ndarray:
    polygon = np.asarray(polygon, dtype=np.float64)
    ends = np.roll(polygon, -1, axis=0)
    pieces = []
    for start, end in zip(polygon, ends):
        num = max(1, int(np.ceil(np.linalg.norm(end - start) / step)))
        pieces.append(start + (end - start) * (np.arange(num) / num)[:, None])
    return np.concatenate(pieces)


def outline_distance(polygon_a: np.ndarray, polygon_b: np.ndarray, *, step: float = 0.001) -> float:
    """Symmetric Hausdorff distance between two closed outlines ((V, 2) metres), sampled every `step`."""
    from scipy.spatial import cKDTree

    a, b = _densify(polygon_a, step), _densify(polygon_b, step)
    return float(max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max()))


def plane_errors(plane: np.ndarray, truth: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """(angle between normals in degrees, largest height difference over the (K, 2) XY points in metres)."""
    plane, truth = np.asarray(plane, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    angle = float(np.degrees(np.arccos(np.clip(abs(plane[:3] @ truth[:3]), 0.0, 1.0))))
    z_plane = -(xy @ plane[:2] + plane[3]) / plane[2]
    z_truth = -(xy @ truth[:2] + truth[3]) / truth[2]
    return angle, float(np.abs(z_plane - z_truth).max())


def tilted_frame(points: np.ndarray, truth: dict, degrees: float, seed: int) -> tuple[np.ndarray, dict]:
    """The scan and its truth in a world frame off level by `degrees` (about a horizontal axis whose direction
    the seed draws, through the truth floor's centre): an extrinsic calibration or a support that is not
    quite level. The simulator's worlds are exactly level, which a detection that favours level floors
    would exploit; the real PhoXi scans' floors lie 0.2-1.7 degrees off (docs/LOCALIZATION.md).

    points : (N, 3) or (H, W, 3), NaN rows kept. truth : a bin_truth record (numpy or lists).
    Returns (points float32 of the same shape, a new truth record: floor and support planes and the
    outlines moved; rim_z and floor_z, heights at the pivot, stay)."""
    from scipy.spatial.transform import Rotation

    azimuth = np.random.default_rng(seed).uniform(0.0, 2 * np.pi)
    rotation = Rotation.from_rotvec(np.radians(degrees) * np.array([np.cos(azimuth), np.sin(azimuth), 0.0])).as_matrix()
    outline = next((truth.get(key) for key in ("inner_floor_polygon_xy", "inner_rim_polygon_xy")
                    if truth.get(key) is not None), None)
    finite = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centre_xy = (np.asarray(outline, dtype=np.float64).mean(axis=0) if outline is not None
                 else np.nanmedian(finite[:, :2], axis=0))
    centre = np.array([*centre_xy, truth["floor_z"]])

    def move(xyz):
        return (np.asarray(xyz, dtype=np.float64) - centre) @ rotation.T + centre

    def move_plane(plane):
        plane = np.asarray(plane, dtype=np.float64)
        normal = rotation @ plane[:3]
        return np.append(normal, plane[3] + plane[:3] @ centre - normal @ centre)

    def move_polygon(polygon, z):
        if polygon is None:
            return None
        polygon = np.asarray(polygon, dtype=np.float64)
        return move(np.column_stack([polygon, np.full(len(polygon), z)]))[:, :2]

    moved = dict(truth)
    moved["floor_plane"] = move_plane(truth["floor_plane"])
    if truth.get("support_plane") is not None:
        moved["support_plane"] = move_plane(truth["support_plane"])
    moved["inner_rim_polygon_xy"] = move_polygon(truth["inner_rim_polygon_xy"], truth["rim_z"])
    if truth.get("inner_floor_polygon_xy") is not None:
        moved["inner_floor_polygon_xy"] = move_polygon(truth["inner_floor_polygon_xy"], truth["floor_z"])
    shape = np.shape(points)
    return move(np.reshape(points, (-1, 3))).astype(np.float32).reshape(shape), moved
