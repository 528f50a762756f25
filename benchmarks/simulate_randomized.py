"""Throughput of randomized scene simulation (scans per minute, one process) and where the time goes
(physics settling vs ray casting + noise), with 1 and several views (cameras) per fill level.

    OMP_NUM_THREADS=1 python benchmarks/simulate_randomized.py [--resolution 512] [--scenes 4]
        [--scans-per-scene 4] [--views 1 2] [--workpiece random]

Each row simulates the same seeds (the same cells and drop sequences), so the rows compare like with like;
the part count is drawn as in `binseg simulate` (20-100 % of a full bin, at most 130).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from binseg.simulation import physics, scene, simulate_scene

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--scans-per-scene", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--views", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--workpiece", default="random")
    args = parser.parse_args()

    # Time the two stages by wrapping them (the wrappers add nothing measurable).
    spent = {"physics": 0.0, "render": 0.0}

    def timed(name, function):
        def wrapper(*a, **k):
            start = time.perf_counter()
            try:
                return function(*a, **k)
            finally:
                spent[name] += time.perf_counter() - start
        return wrapper

    physics.DropPhysics.drop = timed("physics", physics.DropPhysics.drop)
    scene.render_meshes = timed("render", scene.render_meshes)
    print(f"{args.resolution} x {args.resolution}, {args.scenes} scenes, workpiece {args.workpiece}")
    print(f"{'scans/scene':>11s} {'views/fill':>10s} {'scans/min':>9s} {'mean parts':>10s} {'physics s':>9s} "
          f"{'render s':>8s} {'total s':>7s}")
    for per_scene, views in [(n, v) for n in args.scans_per_scene for v in args.views]:
        spent.update(physics=0.0, render=0.0)
        parts, scans = [], 0
        start = time.perf_counter()
        for seed in range(args.scenes):
            result = simulate_scene(seed=seed, randomize=True, workpiece=args.workpiece, resolution=args.resolution,
                                    scans_per_scene=per_scene, views_per_fill=views)
            scans += len(result)
            parts.append(result[-1].meta["num_parts"])
        total = time.perf_counter() - start
        print(f"{per_scene:11d} {views:10d} {scans / total * 60:9.1f} {np.mean(parts):10.1f} {spent['physics']:9.1f} "
              f"{spent['render']:8.1f} {total:7.1f}", flush=True)


if __name__ == "__main__":
    main()
