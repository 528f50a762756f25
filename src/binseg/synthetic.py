"""A tiny built-in scene with an exact answer: a bin (floor and rim walls) holding flat rectangular parts,
sampled as a jittered top-down point set with sensor-like dropouts. Used by tests, benchmarks and the demo
before (and beside) the physics simulator; it needs nothing beyond numpy."""

from __future__ import annotations

import numpy as np

from binseg.types import BACKGROUND, WORKPIECE, PointCloud


def make_toy_scene(*, seed: int = 0, bin_size: tuple[float, float] = (0.4, 0.3), wall_height: float = 0.15,
                   wall_thickness: float = 0.01, num_parts: int = 6, part_size: tuple[float, float] = (0.06, 0.04),
                   part_thickness: float = 0.004, spacing: float = 0.001, jitter: float = 1.0, dropout: float = 0.1,
                   noise_std: float = 0.0) -> PointCloud:
    """A labelled z-up cloud of a bin with num_parts flat plates lying (possibly stacked) on its floor.

    Points sample the visible top surface every `spacing` metres, jittered by up to jitter * spacing / 2
    (jitter < 1 keeps one point per cell on a grid of that spacing); `dropout` of them are removed
    at random; heights get Gaussian noise of `noise_std` metres. Floor at z = 0, bin centred at the origin.
    """
    rng = np.random.default_rng(seed)
    half_x, half_y = bin_size[0] / 2, bin_size[1] / 2
    num_x, num_y = int(bin_size[0] / spacing) + 1, int(bin_size[1] / spacing) + 1
    x, y = np.meshgrid(np.linspace(-half_x, half_x, num_x), np.linspace(-half_y, half_y, num_y))
    x = x.ravel() + rng.uniform(-1, 1, x.size) * jitter * spacing / 2
    y = y.ravel() + rng.uniform(-1, 1, y.size) * jitter * spacing / 2
    z = np.zeros_like(x)
    labels = np.full(x.size, BACKGROUND, dtype=np.uint8)
    is_wall = (np.abs(x) > half_x - wall_thickness) | (np.abs(y) > half_y - wall_thickness)
    z[is_wall] = wall_height
    margin = wall_thickness + max(part_size) / 2
    for _ in range(num_parts):
        centre = rng.uniform([-half_x + margin, -half_y + margin], [half_x - margin, half_y - margin])
        angle = rng.uniform(0, np.pi)
        cos, sin = np.cos(angle), np.sin(angle)
        local_x = (x - centre[0]) * cos + (y - centre[1]) * sin
        local_y = -(x - centre[0]) * sin + (y - centre[1]) * cos
        inside = (np.abs(local_x) < part_size[0] / 2) & (np.abs(local_y) < part_size[1] / 2) & ~is_wall
        top = z[inside].max(initial=0.0) + part_thickness  # stacks on whatever lies below
        z[inside] = top
        labels[inside] = WORKPIECE
    z = z + rng.normal(0, noise_std, z.size) if noise_std > 0 else z
    keep = rng.random(x.size) >= dropout
    points = np.stack([x, y, z], axis=1)[keep].astype(np.float32)
    return PointCloud(points=points, labels=labels[keep])
