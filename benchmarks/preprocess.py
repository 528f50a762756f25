"""Preprocessing speed: each stage and the whole chain (cloud -> standardized frame, mask -> point labels)
on a 300k-point cloud at 1 mm with about 20 % empty cells, and each vectorized stage as a ratio to a naive
per-element Python loop run on a crop and scaled to the full size.

    .venv/bin/python benchmarks/preprocess.py
"""

from __future__ import annotations

import time

import numpy as np

from binseg.config import PreprocessConfig
from binseg.filling import fill_holes
from binseg.framing import fit_frame, standardize
from binseg.pipeline import frame_mask_to_labels, preprocess
from binseg.projection import cloud_to_depth, fit_grid, mask_to_labels
from binseg.synthetic import make_toy_scene

REPEATS = 7


def best_ms(function, repeats=REPEATS):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), result


def naive_projection(points, grid):
    """Reference: one point at a time."""
    rows, cols = grid.shape
    depth = np.full((rows, cols), np.nan)
    winner = np.full((rows, cols), -1)
    for index, (x, y, z) in enumerate(points.tolist()):
        col = int(np.floor((x - grid.origin_xy[0]) / grid.pixel_size + 0.5))
        row = int(np.floor((y - grid.origin_xy[1]) / grid.pixel_size + 0.5))
        if 0 <= row < rows and 0 <= col < cols and not (z <= depth[row, col]):
            depth[row, col], winner[row, col] = z, index
    return depth


def naive_fill(depth, kernel):
    """Reference: blur-k one pixel at a time."""
    depth = depth.copy()
    radius = kernel // 2
    rows, cols = depth.shape
    while np.isnan(depth).any():
        new = depth.copy()
        for row in range(rows):
            for col in range(cols):
                if np.isnan(depth[row, col]):
                    patch = depth[max(row - radius, 0):row + radius + 1, max(col - radius, 0):col + radius + 1]
                    values = patch[~np.isnan(patch)]
                    if values.size:
                        new[row, col] = values.mean()
        depth = new
    return depth


def main() -> None:
    cloud = make_toy_scene(bin_size=(0.624, 0.6), spacing=0.001, jitter=0.5, dropout=0.2, num_parts=25, seed=0)
    points = cloud.points
    config = PreprocessConfig(pixel_size=0.001, frame_size=800, fill_kernel=5)
    grid = fit_grid(points, pixel_size=config.pixel_size, frame_size=config.frame_size)
    depth_map = cloud_to_depth(points, grid)
    empty = depth_map.is_empty.mean()
    print(f"cloud: {len(points)} points, grid {grid.shape[0]}x{grid.shape[1]} at {grid.pixel_size * 1e3:g} mm, "
          f"{empty:.1%} empty cells, frame {config.frame_size}, fill k={config.fill_kernel}")

    stages = {}
    stages["fit grid"], _ = best_ms(lambda: fit_grid(points, pixel_size=0.001, frame_size=800))
    stages["project"], _ = best_ms(lambda: cloud_to_depth(points, grid))
    stages["fill"], (filled, _) = best_ms(lambda: fill_holes(depth_map.depth, kernel=5))
    framing = fit_frame(grid.shape, 800)
    stages["frame + standardize"], _ = best_ms(
        lambda: standardize(framing.to_frame(filled), framing.grid_in_frame()))
    mask = np.random.default_rng(0).random(grid.shape) < 0.3
    stages["back to points"], _ = best_ms(lambda: mask_to_labels(mask, depth_map))

    unlabelled = type(cloud)(points)
    chain_ms, _ = best_ms(lambda: _chain(unlabelled, config))
    labelled_ms, _ = best_ms(lambda: _chain(cloud, config))

    # Naive references on a crop, scaled per element.
    crop_points = points[:20000]
    naive_project_ms, _ = best_ms(lambda: naive_projection(crop_points, grid), repeats=1)
    naive_project_full = naive_project_ms * len(points) / len(crop_points)
    crop = depth_map.depth[:60, :60]
    naive_fill_ms, _ = best_ms(lambda: naive_fill(crop, 5), repeats=1)
    fast_crop_ms, _ = best_ms(lambda: fill_holes(crop, kernel=5))
    naive_fill_full = naive_fill_ms * depth_map.depth.size / crop.size

    print(f"\n{'stage':<22}{'ms':>9}")
    for name, value in stages.items():
        print(f"{name:<22}{value:9.2f}")
    print(f"{'whole chain':<22}{chain_ms:9.2f}   cloud -> standardized frame -> mask back to points (target < 50 ms)")
    print(f"{'  with label voting':<22}{labelled_ms:9.2f}   (training: labels carried to cells and frame)")
    print("\nvectorized vs naive per-element Python loop (naive timed on a crop, scaled):")
    print(f"  projection: naive {naive_project_full:8.0f} ms vs {stages['project']:.2f} ms -> "
          f"{naive_project_full / stages['project']:.0f}x faster")
    print(f"  blur-5 fill: naive {naive_fill_full:8.0f} ms vs {stages['fill']:.2f} ms -> "
          f"{naive_fill_full / stages['fill']:.0f}x faster  (on the 60x60 crop itself: "
          f"{naive_fill_ms:.1f} vs {fast_crop_ms:.3f} ms, {naive_fill_ms / fast_crop_ms:.0f}x)")


def _chain(cloud, config):
    prepared = preprocess(cloud, config)
    return frame_mask_to_labels(prepared.network_input > 0, prepared)


if __name__ == "__main__":
    main()
