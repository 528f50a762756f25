"""Planes for bin localization: least-squares fits and RANSAC (Open3D) among upward-facing planes.

A plane is a (4,) float64 array (a, b, c, d) with a unit normal pointing up (c > 0): a point (x, y, z)
lies at signed height a x + b y + c z + d above it, metres.
"""

from __future__ import annotations

import numpy as np


def plane_height(plane: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) float64 signed distance of (N, 3) points above the plane, metres (NaN rows give NaN).

    >>> plane_height(np.array([0.0, 0.0, 1.0, -0.5]), np.array([[1.0, 2.0, 0.75]])).tolist()
    [0.25]
    """
    points = np.asarray(points, dtype=np.float64)
    return points @ np.asarray(plane[:3], dtype=np.float64) + float(plane[3])


def plane_z(plane: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) float64 z of the plane above (N, 2) XY positions, metres."""
    xy = np.asarray(xy, dtype=np.float64)
    return -(xy @ np.asarray(plane[:2], dtype=np.float64) + plane[3]) / plane[2]


def plane_tilt_deg(plane: np.ndarray) -> float:
    """Angle between the plane normal and +z, degrees."""
    return float(np.degrees(np.arccos(np.clip(abs(plane[2]) / np.linalg.norm(plane[:3]), 0.0, 1.0))))


def normalize_plane(plane) -> np.ndarray:
    """(4,) float64 with a unit normal pointing up (c >= 0)."""
    plane = np.asarray(plane, dtype=np.float64)
    plane = plane / np.linalg.norm(plane[:3])
    return -plane if plane[2] < 0 else plane


def fit_plane(points: np.ndarray) -> np.ndarray:
    """Total-least-squares plane through (N, 3) points (N >= 3), normal up.

    >>> xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    >>> plane = fit_plane(np.column_stack([xy, 0.1 * xy[:, 0] + 2.0]))   # z = 0.1 x + 2
    >>> np.allclose(plane, np.array([-0.1, 0.0, 1.0, -2.0]) / np.sqrt(1.01))
    True
    """
    points = np.asarray(points, dtype=np.float64)
    centre = points.mean(axis=0)
    # The normal is the direction of least spread: the last right-singular vector.
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[-1]
    return normalize_plane(np.append(normal, -normal @ centre))


def angle_between_deg(plane_a: np.ndarray, plane_b: np.ndarray) -> float:
    """Angle between two planes' normals, degrees."""
    cos = abs(float(np.dot(plane_a[:3], plane_b[:3]))) / (np.linalg.norm(plane_a[:3]) * np.linalg.norm(plane_b[:3]))
    return float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))


def upward_planes(points: np.ndarray, *, threshold: float, max_planes: int = 4, max_tilt_deg: float = 12.0,
                  min_inliers: int = 30, iterations: int = 200, seed: int = 0,
                  max_points: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sequential RANSAC (Open3D's segment_plane): the largest planes of a cloud, largest first, keeping
    those tilted at most max_tilt_deg from horizontal.

    points : (N, 3) float64, metres, z up. threshold : inlier distance, metres.
    max_points : RANSAC samples at most this many of the remaining points (evenly); inliers are then
        counted over all of them.
    Returns [(plane (4,), inlier (N,) bool)], each inlier set refit by least squares.
    """
    import open3d as o3d

    # segment_plane draws from Open3D's global generator; seed it so a scan always gives one answer.
    o3d.utility.random.seed(seed)
    points = np.asarray(points, dtype=np.float64)
    is_free = np.ones(len(points), dtype=bool)
    found = []
    for _ in range(max_planes):
        remaining = np.flatnonzero(is_free)
        if len(remaining) < max(min_inliers, 3):
            break
        step = 1 if max_points is None else max(1, len(remaining) // max_points)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[remaining[::step]]))
        model, _ = cloud.segment_plane(distance_threshold=threshold, ransac_n=3, num_iterations=iterations)
        plane = normalize_plane(model)
        inlier = is_free & (np.abs(plane_height(plane, points)) < threshold)
        if inlier.sum() < min_inliers:
            break
        if plane_tilt_deg(plane) <= max_tilt_deg:
            plane = fit_plane(points[inlier])
            found.append((plane, inlier))
        is_free &= ~inlier
    return found
