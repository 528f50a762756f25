"""End-to-end speed of Segmenter on a simulated 512x512 scan (about 260k points), per stage, for the torch
and onnx backends, as a ratio to the paper's 80 ms (its FCN-8s alone on a V100 GPU); and the paper-faithful
FCN-8s at 800x800 on this CPU for comparison.

    .venv/bin/python benchmarks/segment.py [--model M] [--repeats 20] [--skip-fcn]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER_MS = 80.0


def simulated_scan():
    from binseg.simulation import simulate_scene

    scans = simulate_scene(bin="paper_large", workpiece="l_bracket", num_parts=80, noise="phoxi", seed=7,
                           scans_per_scene=1, resolution=512)
    return scans[-1].points


def time_segmenter(segmenter, points, repeats):
    segmenter.segment(points)  # warm-up
    rows = []
    for _ in range(repeats):
        rows.append(segmenter.segment(points).timings_ms)
    return {key: float(np.median([row[key] for row in rows])) for key in rows[0]}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--skip-fcn", action="store_true")
    args = parser.parse_args()

    from binseg.segment import Segmenter

    points = simulated_scan()
    finite = np.isfinite(points).all(axis=-1).sum()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; scan "
          f"{points.shape[0]}x{points.shape[1]}, {finite} valid points")
    results = {}
    for backend in ("torch", "onnx"):
        segmenter = Segmenter.load(args.model, backend=backend)
        results[backend] = time_segmenter(segmenter, points, args.repeats)
    info = segmenter.info
    print(f"model: {info.get('arch')} {info.get('hyper')} frame {segmenter.preprocess_config.frame_size}, "
          f"pixel size rule {segmenter.preprocess_config.pixel_size_rule} from "
          f"{segmenter.preprocess_config.pixel_size * 1e3:g} mm; median of {args.repeats} runs\n")
    stages = list(results["torch"])
    print(f"{'stage (ms)':<16}" + "".join(f"{b:>10}" for b in results))
    for stage in stages:
        print(f"{stage:<16}" + "".join(f"{results[b][stage]:10.1f}" for b in results))
    for backend, row in results.items():
        total = row["segment_total"]
        print(f"{backend}: whole pipeline {total:.1f} ms = {total / PAPER_MS:.2f}x the paper's 80 ms network-only "
              f"GPU time (target < 100 ms on this CPU: {'met' if total < 100 else 'NOT met'})")

    if not args.skip_fcn:
        import torch

        from binseg.network.build import create_model

        model = create_model("fcn8s").eval()
        frame = torch.zeros((1, 1, 800, 800))
        with torch.inference_mode():
            model(frame)
            start = time.perf_counter()
            model(frame)
            fcn_ms = (time.perf_counter() - start) * 1e3
        print(f"paper-faithful FCN-8s, one 800x800 forward on this CPU: {fcn_ms:.0f} ms = {fcn_ms / PAPER_MS:.0f}x "
              f"the paper's 80 ms on a V100; the default pipeline is {fcn_ms / results['onnx']['segment_total']:.0f}x "
              "faster end to end")


if __name__ == "__main__":
    main()
