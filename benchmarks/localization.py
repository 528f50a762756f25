"""Bin detection: time per scan at 300k and 3M points, and accuracy on varied procedural scenes.

    PYTHONPATH=src python benchmarks/localization.py [--scenes 30]

Accuracy: floor plane within 1 degree and 5 mm, interior outline (rim level) within 1 cm (symmetric
Hausdorff distance to the truth), on random_tote_scene(seed) for seeds 0..scenes-1."""

from __future__ import annotations

import argparse
import time

import numpy as np

from binseg.localization import detect_bin
from binseg.localization.scenes import ToteScene, bin_truth, make_tote_scene, outline_distance, plane_errors, random_tote_scene


def _resample(points: np.ndarray, num: int, rng) -> np.ndarray:
    index = rng.integers(0, len(points), num)
    return (points[index] + rng.normal(0, 0.0003, (num, 3))).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    base = make_tote_scene(ToteScene(spacing=0.002, num_parts=10, seed=1))
    for num in (300_000, 3_000_000):
        points = _resample(base, num, rng)
        detect_bin(points)
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            detection = detect_bin(points)
            times.append((time.perf_counter() - start) * 1e3)
        print(f"{num:>9,d} points: detect_bin median {np.median(times):.1f} ms (min {min(times):.1f}); "
              f"stages {detection.diagnostics['timings_ms']}")
    passed = 0
    for seed in range(args.scenes):
        scene = random_tote_scene(seed)
        detection = detect_bin(make_tote_scene(scene))
        truth = bin_truth(scene)
        rim = np.asarray(truth["inner_rim_polygon_xy"])
        angle, height = plane_errors(detection.floor_plane, np.asarray(truth["floor_plane"]), rim)
        outline = outline_distance(detection.inner_polygon_xy, rim) if detection.is_bin else float("inf")
        ok = detection.is_bin and angle < 1 and height < 0.005 and outline < 0.01
        passed += ok
        print(f"scene {seed:3d}: {detection.kind:12s} floor {angle:.2f} deg {height * 1e3:5.1f} mm, "
              f"outline {outline * 1e3:6.1f} mm {'ok' if ok else 'FAIL'}")
    print(f"{passed} of {args.scenes} scenes within 1 deg / 5 mm / 1 cm ({passed / args.scenes:.0%})")


if __name__ == "__main__":
    main()
