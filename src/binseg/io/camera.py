"""Camera files: pinhole intrinsics (JSON), camera-to-world extrinsics (JSON / NPY / text / PhoXi .tf),
and depth image -> organized point cloud in the camera frame (x right, y down, z along the optical axis)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from binseg._checks import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels; image size when known."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"intrinsics {name} must be a positive number of pixels, got {value}")

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def to_json(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}


def read_intrinsics(path: str | Path) -> Intrinsics:
    """JSON with fx, fy, cx, cy (optional width, height), a 3x3 "K", or PhoXi/autolab keys (_fx, ...)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"intrinsics file {path} must be JSON with fx, fy, cx, cy, got unreadable text ({error})")
    if not isinstance(record, dict):
        raise InputError(f"intrinsics file {path} must hold a JSON object with fx, fy, cx, cy")
    record = {key.lstrip("_"): value for key, value in record.items()}
    # autolab's .intr files write "_K": 0 beside the four numbers: a K that is no list is only read when
    # the numbers are missing.
    if "K" in record and (isinstance(record["K"], list) or "fx" not in record):
        matrix = _matrix_field(record["K"], path)
        record.update(fx=matrix[0, 0], fy=matrix[1, 1], cx=matrix[0, 2], cy=matrix[1, 2])
    missing = [key for key in ("fx", "fy", "cx", "cy") if key not in record]
    if missing:
        raise InputError(f"intrinsics file {path} must give fx, fy, cx, cy; missing {', '.join(missing)}")
    values = {key: _number_field(record, key, path) for key in ("fx", "fy", "cx", "cy")}
    size = {key: _size_field(record, key, path) for key in ("width", "height") if record.get(key) is not None}
    return Intrinsics(**values, **size)


def _number_field(record: dict, key: str, path: Path) -> float:
    value = record[key]
    # bool is an int to Python, and a JSON string of digits is a typo in a hand-written file: refuse both.
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not np.isfinite(value):
        raise InputError(f"intrinsics {key} in {path} must be a finite number of pixels, got {value!r}; "
                         "write it as a JSON number")
    return float(value)


def _size_field(record: dict, key: str, path: Path) -> int:
    value = record[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value <= 0:
        raise InputError(f"intrinsics {key} in {path} must be a positive whole number of pixels, got {value!r}; "
                         "write the image size as JSON integers, or leave it out")
    return int(value)


def _matrix_field(value, path: Path) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.size != 9 or not np.isfinite(matrix).all():
        shape = "unreadable entries" if matrix is None else f"{matrix.size} numbers"
        raise InputError(f"intrinsics K in {path} must be a 3x3 matrix of 9 finite numbers, got {shape}; "
                         "write [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return matrix.reshape(3, 3)


def _parse_matrix_text(text: str, path: Path) -> np.ndarray:
    rows = []
    names = 0
    for line in text.splitlines():
        fields = line.replace(",", " ").split()
        if not fields:
            continue
        try:
            rows.append([float(value) for value in fields])
        except ValueError:
            names += 1  # frame names, as in PhoXi/autolab .tf files
    if names and len(rows) == 4 and [len(r) for r in rows] == [3, 3, 3, 3]:
        # autolab RigidTransform .tf: translation, then the three rows of the rotation.
        transform = np.eye(4)
        transform[:3, 3] = rows[0]
        transform[:3, :3] = rows[1:]
        return transform
    values = [value for row in rows for value in row]
    if len(values) == 16:
        return np.asarray(values).reshape(4, 4)
    if len(values) == 12:
        return np.vstack([np.asarray(values).reshape(3, 4), [0, 0, 0, 1]])
    raise InputError(f"extrinsics file {path} must hold a 4x4 (or 3x4) matrix, got {len(values)} numbers")


def read_extrinsics(path: str | Path) -> np.ndarray:
    """Camera-to-world 4x4 transform T_world_from_cam (float64) from JSON, NPY or text.

    JSON: a 4x4 nested list, or an object with "T_world_from_cam" / "matrix" / "T", or
    "rotation" (3x3) plus "translation" (3,). Text: 16 or 12 numbers, or the autolab .tf layout.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"extrinsics file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            matrix = np.load(path, allow_pickle=False)
        elif suffix == ".json":
            record = json.loads(path.read_text())
            if isinstance(record, dict):
                for key in ("T_world_from_cam", "matrix", "T", "transform"):
                    if key in record:
                        record = record[key]
                        break
                else:
                    if "rotation" in record and "translation" in record:
                        matrix = np.eye(4)
                        matrix[:3, :3] = np.asarray(record["rotation"], dtype=float).reshape(3, 3)
                        matrix[:3, 3] = np.asarray(record["translation"], dtype=float).reshape(3)
                        record = matrix
            matrix = np.asarray(record, dtype=float)
        else:
            matrix = _parse_matrix_text(path.read_text(), path)
    except (ValueError, UnicodeDecodeError, json.JSONDecodeError) as error:
        if isinstance(error, InputError):
            raise
        raise InputError(f"extrinsics file {path} must hold a 4x4 matrix, got unreadable content ({error})")
    return check_transform(matrix, f"extrinsics {path}")


def check_transform(matrix, name: str = "transform") -> np.ndarray:
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0, 0, 0, 1]])
    if matrix.shape != (4, 4):
        raise InputError(f"{name} must be a 4x4 matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise InputError(f"{name} must be finite, got NaN or inf entries")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise InputError(f"{name} must have last row [0 0 0 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    determinant = np.linalg.det(rotation)
    if abs(determinant) < 1e-9:
        raise InputError(f"{name} must be invertible, got a rotation part with determinant {determinant:.3g}")
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3) or determinant < 0:
        raise InputError(
            f"{name} must be a rigid transform (orthonormal rotation, det +1), got det {determinant:.4f}; "
            "give a camera-to-world pose in metres"
        )
    return matrix


def depth_to_points(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Back-project a depth image to an organized cloud in the camera frame.

    depth : (rows, cols) float ndarray — metres along the optical axis; 0 or NaN = no measurement.
    Returns (rows * cols, 3) float32 — metres, camera frame; NaN rows for missing pixels.

    >>> K = Intrinsics(fx=2.0, fy=2.0, cx=0.5, cy=0.5, width=2, height=2)
    >>> depth_to_points(np.array([[1.0, 0.0], [2.0, 2.0]]), K).round(2).tolist()
    [[-0.25, -0.25, 1.0], [nan, nan, nan], [-0.5, 0.5, 2.0], [0.5, 0.5, 2.0]]
    """
    rows, cols = depth.shape
    if intrinsics.width is not None and intrinsics.height is not None and (
        intrinsics.width != cols or intrinsics.height != rows
    ):
        raise InputError(
            f"intrinsics image size {intrinsics.width}x{intrinsics.height} does not match the depth image "
            f"{cols}x{rows} (width x height); use the intrinsics of this sensor mode"
        )
    z = np.asarray(depth, dtype=np.float32)
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan).astype(np.float32)
    u, v = np.meshgrid(np.arange(cols, dtype=np.float32), np.arange(rows, dtype=np.float32))
    x = (u - np.float32(intrinsics.cx)) * z / np.float32(intrinsics.fx)
    y = (v - np.float32(intrinsics.cy)) * z / np.float32(intrinsics.fy)
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


#: --frame level: the support is the largest plane whose normal lies within this many degrees of the flipped
#: optical axis (a camera tilted further than this sees walls as squarely as floors).
LEVEL_MAX_TILT_DEG = 40.0
#: Points the plane search reads (a random subset), and planes it looks at.
LEVEL_MAX_POINTS, LEVEL_MAX_PLANES = 50_000, 6
#: Planes facing up with at least this share of the largest one's points compete for the support.
LEVEL_MIN_SHARE = 0.2


def level_transform(points: np.ndarray, *, max_tilt_deg: float = LEVEL_MAX_TILT_DEG, seed: int = 0) -> np.ndarray:
    """(4, 4) rotation about the origin that turns a roughly z-up cloud so that its support is level: of the
    large planes facing up (normal within max_tilt_deg of +z, at least LEVEL_MIN_SHARE of the largest one's
    points), the one with the fewest points below it gets the normal +z. What carries the rest lies under it
    (a table, a floor, a bin's floor), while a large part's tilted face has the floor and other parts below its
    plane. For a camera-frame cloud flipped z up (T_UP_FROM_CAM) from a tilted sensor with no extrinsics: what a
    robot cell levels with a calibration, found on the scan itself.

    points : (N, 3) or (H, W, 3) float, metres, NaN rows allowed. Raises InputError when no such plane is
    in view (give the camera's extrinsics instead).
    """
    import open3d as o3d

    from binseg.localization.plane import fit_plane

    flat = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    flat = flat[np.isfinite(flat).all(axis=1)]
    if len(flat) < 100:
        raise InputError(f"--frame level needs at least 100 finite points to find the support, got {len(flat)}")
    rng = np.random.default_rng(seed)
    if len(flat) > LEVEL_MAX_POINTS:
        flat = flat[rng.choice(len(flat), LEVEL_MAX_POINTS, replace=False)]
    # Inliers within 4 mm per metre of range (a stereo sensor's noise grows with distance), at least 5 mm.
    threshold = max(0.005, 0.004 * float(np.median(np.linalg.norm(flat, axis=1))))
    o3d.utility.random.seed(seed)
    facing_up, remaining = [], flat
    for _ in range(LEVEL_MAX_PLANES):
        if len(remaining) < 100:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
        _, inliers = cloud.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=500)
        inliers = np.asarray(inliers)
        if len(inliers) < 100:
            break
        plane = fit_plane(remaining[inliers])           # total least squares, normal up
        if np.degrees(np.arccos(np.clip(plane[2], -1.0, 1.0))) <= max_tilt_deg:
            facing_up.append((plane, len(inliers)))
        remaining = np.delete(remaining, inliers, axis=0)
    if not facing_up:
        raise InputError(f"--frame level found no plane facing up (within {max_tilt_deg:g} degrees of the camera's "
                         "axis) to level the cloud on; give the camera's extrinsics (--extrinsics T_world_from_cam)")
    from scipy.spatial.transform import Rotation

    largest = max(count for _, count in facing_up)
    support = min((plane for plane, count in facing_up if count >= LEVEL_MIN_SHARE * largest),
                  key=lambda plane: float(np.mean(flat @ plane[:3] + plane[3] < -3 * threshold)))
    rotation = Rotation.align_vectors([[0.0, 0.0, 1.0]], [support[:3]])[0].as_matrix()
    transform = np.eye(4)
    transform[:3, :3] = rotation
    return transform


def camera_frame_levelling(points: np.ndarray) -> np.ndarray | None:
    """(4, 4) camera-to-world transform for a cloud that is in its camera's frame (is_camera_frame): flipped z up
    (clouds.T_UP_FROM_CAM), then levelled (level_transform); None for any other cloud. What --frame auto does
    with such a cloud."""
    from binseg.io.clouds import T_UP_FROM_CAM

    points = np.asarray(points)
    if not is_camera_frame(points):
        return None
    return level_transform(points.reshape(-1, 3).astype(np.float64) @ T_UP_FROM_CAM[:3, :3].T) @ T_UP_FROM_CAM


def is_camera_frame(points: np.ndarray) -> bool:
    """Whether a cloud is in its camera's optical frame: an organized (H, W, 3) one by its pixel grid
    (looks_like_camera_frame), any other ((N, 3), or a single row as an unorganized PointCloud2 has) by its
    points lying on a pinhole camera's pixel rays (looks_like_pinhole_rays)."""
    points = np.asarray(points)
    if points.ndim == 3 and min(points.shape[:2]) >= 4:
        return looks_like_camera_frame(points)
    return points.shape[-1:] == (3,) and looks_like_pinhole_rays(points.reshape(-1, 3))


#: Pixel ray directions x/z (and y/z) of one image column (row) agree to float32 rounding, ~1e-7; neighbouring
#: columns differ by 1/fx, over 1e-4 for any sensor below 10,000 pixels of focal length.
RAY_TOLERANCE = 1e-5
#: At most this many points are looked at (a sample holds the lattice as well as all of them).
RAY_MAX_POINTS = 200_000


def looks_like_pinhole_rays(points: np.ndarray, *, min_depth_spread: float = 0.02,
                            tolerance: float = RAY_TOLERANCE) -> bool:
    """Whether an unorganized (N, 3) cloud is a depth image back-projected in its camera's frame, with its missing
    pixels dropped (a PLY export, an unorganized PointCloud2): every point in front of the camera (z > 0), and
    x / z and y / z each taking a few evenly spaced values, (column - cx) / fx and (row - cy) / fy. A cloud in any
    other frame (z up, turned or moved), filtered or resampled, spreads those ratios continuously; a lens model
    with distortion breaks the lattice too (then this says False).
    tolerance : largest spread of one column's (row's) ratio, and of the lattice's fit, in units of the ratio."""
    points = np.asarray(points).reshape(-1, 3)
    points = np.asarray(points[::max(1, len(points) // RAY_MAX_POINTS)], dtype=np.float64)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 1000 or (points[:, 2] <= 0).mean() > 0.001 or np.ptp(points[:, 2]) < min_depth_spread:
        return False
    front = points[points[:, 2] > 0]
    return all(_on_even_lattice(front[:, axis] / front[:, 2], tolerance) for axis in (0, 1))


def _on_even_lattice(values: np.ndarray, tolerance: float) -> bool:
    """Whether values cluster on a few points a + k p (integers k): each cluster within tolerance, at least four
    values in a cluster on average, and the clusters' gaps whole multiples of one pitch p."""
    ordered = np.sort(values)
    starts = np.flatnonzero(np.diff(ordered) > tolerance) + 1
    bounds = np.concatenate([[0], starts, [len(ordered)]])
    if not 8 <= len(bounds) - 1 <= len(ordered) / 4:
        return False
    low, high = ordered[bounds[:-1]], ordered[bounds[1:] - 1]
    if np.max(high - low) > tolerance:
        return False
    gaps = np.diff((low + high) / 2)
    pitch = float(np.median(gaps))
    steps = gaps / pitch
    return bool(np.all(np.abs(steps - np.round(steps)) * pitch <= tolerance))


#: Degree of the polynomial in the pixel's column and row that a camera's ray directions follow: a pinhole's are
#: linear; a lens model's radial and tangential distortion (k1 up to +-0.3) leaves residuals under 3e-4.
RAY_POLYNOMIAL_DEGREE = 5


def looks_like_camera_frame(points: np.ndarray, *, min_depth_spread: float = 0.02, tolerance: float = 1e-3) -> bool:
    """Whether an organized (H, W, 3) cloud is in its camera's optical frame: every point in front of the camera
    (z > 0), and each pixel's x / z and y / z (its ray's direction) a smooth function of the pixel alone, whatever
    its depth, over a depth spread of at least min_depth_spread metres. A pinhole's rays are linear in the column and
    the row; a lens model with distortion, or a camera frame turned about the optical centre, bends them smoothly
    (fitted by a RAY_POLYNOMIAL_DEGREE polynomial). In any frame whose origin is not the optical centre (z up,
    moved) the ratios jump with the depth at every edge: on simulated and real world-frame scans the fit's residual
    is 0.08 or more.
    tolerance : largest residual (99th percentile) of the ratios' least-squares fit (dimensionless)."""
    points = np.asarray(points)
    if points.ndim != 3 or points.shape[2] != 3 or min(points.shape[:2]) < 4:
        return False
    height, width = points.shape[:2]
    stride = max(1, int(np.sqrt(height * width / 20_000)))  # ~20k pixels tell as much as all
    sampled = np.asarray(points[::stride, ::stride], dtype=np.float64)
    rows, cols = np.nonzero(np.isfinite(sampled).all(axis=2))
    if len(rows) < 100:
        return False
    xyz = sampled[rows, cols]
    if (xyz[:, 2] <= 0).mean() > 0.001 or np.ptp(xyz[:, 2]) < min_depth_spread:
        return False
    front = xyz[:, 2] > 0
    u, v = (cols[front] * stride - width / 2) / width, (rows[front] * stride - height / 2) / height
    design = np.column_stack([u ** i * v ** j for i in range(RAY_POLYNOMIAL_DEGREE + 1)
                              for j in range(RAY_POLYNOMIAL_DEGREE + 1 - i)])
    for ratio in (xyz[front, 0] / xyz[front, 2], xyz[front, 1] / xyz[front, 2]):
        coefficients = np.linalg.lstsq(design, ratio, rcond=None)[0]
        if np.percentile(np.abs(design @ coefficients - ratio), 99) > tolerance:
            return False
    return True
