"""The depth sensor: a pinhole camera over the bin, ray cast with Open3D's RaycastingScene (Embree).

Meshes in the world frame -> per pixel: depth along the optical axis (metres), the id of the mesh hit,
the surface normal and the hit point. Camera frame: OpenCV (x right, y down, z along the optical axis).
We build the rays ourselves from fx, fy, cx, cy, so there is no 180-degree image rotation to undo
(Open3D's create_rays_pinhole and pybullet's camera disagree by one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from binseg.io.camera import Intrinsics

#: Camera height above the ground, metres (the paper's cell), and its default image size.
CAMERA_HEIGHT = 2.4
RESOLUTION = 512
#: Fraction of the image the bin's outer rim fills (the rest is ground margin).
BIN_FILL = 0.92


@dataclass(frozen=True, eq=False)
class Camera:
    """intrinsics : pixels; T_world_from_cam : (4, 4) float64, metres."""

    intrinsics: Intrinsics
    T_world_from_cam: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.intrinsics.height), int(self.intrinsics.width))

    @property
    def position(self) -> np.ndarray:
        return self.T_world_from_cam[:3, 3].copy()

    def to_json(self) -> dict:
        return {"intrinsics": self.intrinsics.to_json(), "T_world_from_cam": self.T_world_from_cam.tolist(),
                "convention": "OpenCV camera frame (x right, y down, z forward); depth along z"}


def look_down_camera(*, half_extent_xy: tuple[float, float], rim_z: float, ground_z: float,
                     resolution: int = RESOLUTION, height: float = CAMERA_HEIGHT) -> Camera:
    """A square pinhole camera `height` above the ground at the XY origin, looking straight down, with a
    focal length so that the rectangle +-half_extent_xy at rim height fills BIN_FILL of the image.

    Camera x = world x, camera y = world -y, camera z = world -z (a proper rotation).
    """
    cam_z = ground_z + height
    distance = cam_z - rim_z
    focal = BIN_FILL * (resolution / 2) * distance / max(half_extent_xy)
    centre = (resolution - 1) / 2
    intrinsics = Intrinsics(fx=float(focal), fy=float(focal), cx=centre, cy=centre, width=resolution, height=resolution)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.0, 0.0, cam_z]
    return Camera(intrinsics=intrinsics, T_world_from_cam=pose)


def camera_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ray origin (3,) and (H, W, 3) float64 directions whose camera-frame z component is 1,
    so that a ray parameter t is the depth along the optical axis."""
    k = camera.intrinsics
    rows, cols = camera.shape
    u, v = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
    directions_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)
    directions = directions_cam @ camera.T_world_from_cam[:3, :3].T
    return camera.position, directions


@dataclass(frozen=True, eq=False)
class RayHits:
    """Per-pixel result of a cast. t : (H, W) float32 ray parameter (depth for camera rays), inf = miss;
    geometry : (H, W) int64 mesh index, -1 = miss; normal : (H, W, 3) float32 unit world normals;
    points : (H, W, 3) float64 world hit points (NaN = miss)."""

    t: np.ndarray
    geometry: np.ndarray
    normal: np.ndarray
    points: np.ndarray


class RayScene:
    """Meshes (world frame) in one Open3D RaycastingScene; mesh index = order of add()."""

    def __init__(self):
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._ids: list[int] = []

    def add(self, vertices: np.ndarray, faces: np.ndarray) -> int:
        o3d = self._o3d
        geometry_id = self._scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                                o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
        self._ids.append(int(geometry_id))
        return len(self._ids) - 1

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """origins : (3,) or (..., 3), directions : (..., 3) float64 world frame."""
        shape = directions.shape[:-1]
        origins = np.broadcast_to(origins, directions.shape)
        rays = np.concatenate([origins, directions], axis=-1).reshape(-1, 6).astype(np.float32)
        result = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        t = result["t_hit"].numpy().reshape(shape)
        raw_id = result["geometry_ids"].numpy().astype(np.int64).reshape(shape)
        lookup = {gid: index for index, gid in enumerate(self._ids)}
        geometry = np.full(shape, -1, dtype=np.int64)
        hit = np.isfinite(t)
        if hit.any():
            table = np.full(max(self._ids) + 1, -1, dtype=np.int64)
            for gid, index in lookup.items():
                table[gid] = index
            geometry[hit] = table[raw_id[hit]]
        normal = result["primitive_normals"].numpy().reshape(shape + (3,))
        with np.errstate(invalid="ignore"):
            points = np.where(hit[..., None], origins + directions * np.where(hit, t, 0)[..., None].astype(np.float64),
                              np.nan)
        return RayHits(t=t, geometry=geometry, normal=normal, points=points)

    def occluded(self, origin: np.ndarray, targets: np.ndarray, *, tolerance: float = 1e-3) -> np.ndarray:
        """(...,) bool: the segment from origin to each target (..., 3) hits something first (a shadow)."""
        vectors = targets - origin
        hits = self.cast(origin, vectors)
        length = np.linalg.norm(vectors, axis=-1)
        # t is in units of the segment length: occluded if the first hit is short of the target.
        return hits.t < 1.0 - tolerance / np.maximum(length, 1e-9)


@dataclass(frozen=True)
class SensorSpec:
    """An industrial 3D sensor's geometry (approximate public figures; the noise is noise.SENSOR_NOISE[name]).

    native_size : (width, height) pixels of the real sensor (recorded; the simulated image is a square
        window of the view, see sensor_intrinsics).
    fov_deg : (horizontal, vertical) field of view, degrees. working_range : (near, far), metres.
    """

    name: str
    description: str
    native_size: tuple[int, int]
    fov_deg: tuple[float, float]
    working_range: tuple[float, float]

    def to_json(self) -> dict:
        return {"name": self.name, "description": self.description, "native_size": list(self.native_size),
                "fov_deg": list(self.fov_deg), "working_range": list(self.working_range)}


SENSORS = {spec.name: spec for spec in (
    SensorSpec("phoxi-s", "PhoXi S-like structured light", (2064, 1544), (44.3, 33.3), (0.38, 0.53)),
    SensorSpec("phoxi-m", "PhoXi M-like structured light", (2064, 1544), (63.2, 48.8), (0.45, 1.12)),
    SensorSpec("phoxi-l", "PhoXi L-like structured light", (2064, 1544), (55.3, 42.9), (0.87, 2.16)),
    SensorSpec("zivid", "Zivid 2-like colour structured light", (1944, 1200), (56.0, 46.0), (0.3, 1.7)),
    SensorSpec("ensenso", "Ensenso N35-like projected-texture stereo", (1280, 1024), (58.0, 47.0), (0.3, 3.0)),
    SensorSpec("realsense", "RealSense D415-like active stereo", (1280, 720), (65.0, 40.0), (0.3, 3.0)),
)}


def sensor_intrinsics(sensor: SensorSpec, resolution: int, *, principal_offset=(0.0, 0.0)) -> Intrinsics:
    """A square resolution x resolution image covering the sensor's vertical field of view: the central
    square of its view, resampled (square pixels). principal_offset : (dx, dy) pixels off the image centre."""
    focal = (resolution / 2) / math.tan(math.radians(sensor.fov_deg[1]) / 2)
    centre = (resolution - 1) / 2
    return Intrinsics(fx=float(focal), fy=float(focal), cx=float(centre + principal_offset[0]),
                      cy=float(centre + principal_offset[1]), width=int(resolution), height=int(resolution))


def aimed_camera(*, intrinsics: Intrinsics, target: np.ndarray, standoff: float, tilt_deg: float,
                 azimuth_deg: float, roll_deg: float) -> Camera:
    """A camera `standoff` metres from the world point `target` along its optical axis, the axis tilted
    tilt_deg from straight down toward the azimuth (the camera stands on the opposite side), and rotated
    roll_deg about the axis. At tilt 0 and roll 0 it is oriented like look_down_camera."""
    tilt, azimuth, roll = (math.radians(v) for v in (tilt_deg, azimuth_deg, roll_deg))
    forward = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
    # Reference image x: world x turned with the tilt (continuous at tilt 0), then the roll about the axis.
    right = np.cross(forward, [0.0, 1.0, 0.0])
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    right = -right if right[0] < 0 else right
    down = np.cross(forward, right)
    x_axis = math.cos(roll) * right + math.sin(roll) * down
    y_axis = np.cross(forward, x_axis)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x_axis, y_axis, forward])
    pose[:3, 3] = np.asarray(target, dtype=np.float64) - standoff * forward
    return Camera(intrinsics=intrinsics, T_world_from_cam=pose)


def project_points(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (N, 2) pixel (u, v) and (N,) depth along the optical axis, metres."""
    local = (np.asarray(points, dtype=np.float64) - camera.position) @ camera.T_world_from_cam[:3, :3]
    k = camera.intrinsics
    depth = local[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = np.column_stack([k.fx * local[:, 0] / depth + k.cx, k.fy * local[:, 1] / depth + k.cy])
    return pixels, depth
