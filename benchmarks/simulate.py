"""Simulator throughput (scans per minute, averaged over the fill levels of drop sequences) for a small and a
full-size bin, ideal and noisy, and the hole fraction of the projected depth map at several pixel sizes.

    python benchmarks/simulate.py [--resolution 512] [--scenes 2] [--scans-per-scene 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def hole_fraction(scan, pixel_size: float) -> float:
    """Empty cells of the orthographic map over the bin interior (before hole filling)."""
    from binseg.projection import cloud_to_depth
    from binseg.types import Grid

    inner = scan.meta["bin"]["inner_size"]
    half_x, half_y = inner[0] / 2, inner[1] / 2
    cols, rows = int(2 * half_x / pixel_size), int(2 * half_y / pixel_size)
    grid = Grid(origin_xy=(-half_x + pixel_size / 2, -half_y + pixel_size / 2), pixel_size=pixel_size, shape=(rows, cols))
    depth = cloud_to_depth(scan.flat_points, grid).depth
    return float(np.isnan(depth).mean())


def main() -> None:
    from binseg.simulation import simulate_scene

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--scans-per-scene", type=int, default=4)
    args = parser.parse_args()
    cases = [("euro_quarter", "plate_holes"), ("euro_quarter", "random"), ("paper_large", "l_bracket")]
    print(f"{'bin':14s} {'workpiece':12s} {'noise':6s} {'scans/min':>9s} {'parts':>6s}  holes at 2 / 3 / 4 mm")
    for bin_name, workpiece in cases:
        for noise in ("ideal", "phoxi"):
            scans, start = [], time.perf_counter()
            for scene in range(args.scenes):
                scans += simulate_scene(bin=bin_name, workpiece=workpiece, noise=noise, seed=scene,
                                        resolution=args.resolution, scans_per_scene=args.scans_per_scene)
            rate = len(scans) / (time.perf_counter() - start) * 60
            parts = np.mean([s.meta["num_parts"] for s in scans])
            holes = [np.mean([hole_fraction(s, size) for s in scans]) for size in (0.002, 0.003, 0.004)]
            print(f"{bin_name:14s} {workpiece:12s} {noise:6s} {rate:9.1f} {parts:6.1f}  "
                  + " / ".join(f"{h:.1%}" for h in holes), flush=True)


if __name__ == "__main__":
    main()
