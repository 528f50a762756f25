"""The depth sensor: a pinhole camera over the bin, ray cast with Open3D's RaycastingScene (Embree).

Meshes in the world frame -> per pixel: depth along the optical axis (metres), the id of the mesh hit,
the surface normal and the hit point. Camera frame: OpenCV (x right, y down, z along the optical axis).
We build the rays ourselves from fx, fy, cx, cy, so there is no 180-degree image rotation to undo
(Open3D's create_rays_pinhole and pybullet's camera disagree by one).
"""

from __future__ import annotations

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
