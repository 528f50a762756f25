"""Planes for bin localization: least-squares fits and RANSAC among upward-facing planes.

A plane is a (4,) float64 array (a, b, c, d) with a unit normal pointing up (c > 0): a point (x, y, z)
lies at signed height a x + b y + c z + d above it, metres.
"""

from __future__ import annotations

import numpy as np


def compiled_kernels():
    """binseg.localization._compiled (the detection's numba kernels) where numba runs, else None; then the
    numpy code beside each call runs, with the same results. As for the projection
    (binseg.projection._kernels.get, which also honours BINSEG_NUMBA=0), numba is imported on first use."""
    from binseg.projection import _kernels as projection_kernels

    if projection_kernels.get() is None:
        return None
    from binseg.localization import _compiled

    return _compiled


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


def _inlier_counts(heights: np.ndarray, offsets: np.ndarray, threshold: float) -> np.ndarray:
    """(H,) how many rows of the (P, H) heights (probe @ normals.T) lie within threshold of each plane
    once its offset is added: one compiled pass instead of four over the (P, H) matrix."""
    kernels = compiled_kernels()
    if kernels is None:
        return (np.abs(heights + offsets) < threshold).sum(axis=0)
    counts = np.zeros(heights.shape[1], np.int64)
    kernels.inlier_counts(heights, offsets, threshold, counts)
    return counts


def upward_planes(points: np.ndarray, *, threshold: float, max_planes: int = 4, max_tilt_deg: float = 12.0,
                  min_inliers: int = 30, iterations: int = 200, seed: int = 0,
                  max_points: int = 4000) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sequential RANSAC for near-horizontal planes: the largest planes of a cloud tilted at most
    max_tilt_deg, largest first.

    points : (N, 3) float64, metres, z up. threshold : inlier distance, metres.
    iterations : hypotheses per plane (three points each); hypotheses tilted more than max_tilt_deg are
        dropped before counting, so walls never use up a round.
    max_points : inliers of the hypotheses are counted on at most this many of the remaining points
        (evenly spaced); the winner's inliers are then taken over all of them and refit by least squares.
    Returns [(plane (4,), inlier (N,) bool)].

    Written in numpy, vectorized over hypotheses: Open3D's segment_plane took 27 ms per plane on 6000
    points on the 2-core machine, this takes about 1 ms, and it can reject tilted hypotheses up front.
    """
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    is_free = np.ones(len(points), dtype=bool)
    cos_max = np.cos(np.radians(max_tilt_deg))
    found = []
    for _ in range(max_planes):
        remaining = np.flatnonzero(is_free)
        if len(remaining) < max(min_inliers, 3):
            break
        probe = points[remaining[:: max(1, len(remaining) // max_points)]]
        triples = points[remaining[rng.integers(0, len(remaining), (iterations, 3))]]
        normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
        norms = np.linalg.norm(normals, axis=1)
        upward = norms > 0
        normals[upward] /= norms[upward, None]
        upward &= np.abs(normals[:, 2]) >= cos_max
        if not upward.any():
            break
        normals = normals[upward] * np.sign(normals[upward, 2:3])
        offsets = -np.einsum("ij,ij->i", normals, triples[upward, 0])
        counts = _inlier_counts(probe @ normals.T, offsets, threshold)
        best = int(np.argmax(counts))
        plane = np.append(normals[best], offsets[best])
        inlier = is_free & (np.abs(plane_height(plane, points)) < threshold)
        if inlier.sum() < min_inliers:
            break
        plane = fit_plane(points[inlier])
        inlier = is_free & (np.abs(plane_height(plane, points)) < threshold)
        if plane_tilt_deg(plane) <= max_tilt_deg and inlier.sum() >= min_inliers:
            found.append((plane, inlier))
        is_free &= ~inlier
    return found
