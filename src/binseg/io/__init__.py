"""Everything that touches disk: point clouds, depth images, camera files, datasets, atomic writes."""

from binseg.io.atomic import atomic_write_bytes, atomic_write_json, atomic_write_npy, atomic_write_npz
from binseg.io.clouds import read_cloud, write_ply
from binseg.io.camera import Intrinsics, read_extrinsics, read_intrinsics, depth_to_points, level_transform

__all__ = [
    "atomic_write_bytes", "atomic_write_json", "atomic_write_npy", "atomic_write_npz",
    "read_cloud", "write_ply", "Intrinsics", "read_extrinsics", "read_intrinsics", "depth_to_points",
    "level_transform",
]
