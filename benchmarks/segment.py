"""End-to-end speed of Segmenter on a simulated 512x512 scan (about 260k points), per stage, for the torch
and onnx backends, as a ratio to the paper's 80 ms (its FCN-8s alone on a V100 GPU); and the paper-faithful
FCN-8s at 800x800 on this CPU for comparison. Then latency under load (#14): p50 / p99 of a whole
segment() call on an idle machine and with one other busy process (started here, bounded in time), for the
old thread policy (the network uses every core) and binseg's default (binseg.segment.default_num_threads),
with the ratios loaded / idle and new / old.

    .venv/bin/python benchmarks/segment.py [--model M] [--repeats 20] [--load-repeats 100] [--skip-fcn]
        [--skip-load]
    (columns: ' detect' finds the bin in every scan, ' plain' leaves the edge points unrefined, ' axes' projects on
    the world's axes instead of along the bin)
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import subprocess
import sys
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


@contextlib.contextmanager
def busy_process(seconds: float):
    """One other process spinning on a core, as a robot cell's vision PC always runs other work. It ends
    itself after `seconds` even if this script is killed, and is stopped when the block ends."""
    code = f"import time\nend = time.time() + {seconds}\nwhile time.time() < end: pass"
    process = subprocess.Popen([sys.executable, "-c", code])
    try:
        time.sleep(0.5)  # let the scheduler see it before timing
        yield
    finally:
        process.kill()
        process.wait()


def segment_latencies(segmenter, points, repeats: int) -> np.ndarray:
    """Wall time of whole segment() calls, ms (after two warm-ups)."""
    for _ in range(2):
        segmenter.segment(points)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        segmenter.segment(points)
        times.append((time.perf_counter() - start) * 1e3)
    return np.asarray(times)


def latency_under_load(model, points, repeats: int) -> None:
    from binseg.segment import Segmenter, available_cores, default_num_threads

    cores = available_cores()
    policies = {"old: all cores": cores, "new: default": None}
    print(f"\nlatency under load: {repeats} whole segment() calls per row; 'loaded' = one other busy process "
          f"(python busy loop); {cores} cores available, default_num_threads() = {default_num_threads()}")
    print(f"{'backend':<8}{'policy':<18}{'threads':>8}{'idle p50':>10}{'idle p99':>10}{'load p50':>10}"
          f"{'load p99':>10}{'load/idle p50':>15}{'p99':>6}")
    table = {}
    for backend in ("torch", "onnx"):
        for name, threads in policies.items():
            segmenter = Segmenter.load(model, backend=backend, num_threads=threads)
            idle = segment_latencies(segmenter, points, repeats)
            with busy_process(seconds=repeats * 2.0 + 30):
                loaded = segment_latencies(segmenter, points, repeats)
            row = {"idle": np.percentile(idle, [50, 99]), "loaded": np.percentile(loaded, [50, 99])}
            table[backend, name] = row
            used = threads or default_num_threads()
            print(f"{backend:<8}{name:<18}{used:>8}{row['idle'][0]:10.1f}{row['idle'][1]:10.1f}"
                  f"{row['loaded'][0]:10.1f}{row['loaded'][1]:10.1f}"
                  f"{row['loaded'][0] / row['idle'][0]:14.2f}x{row['loaded'][1] / row['idle'][1]:5.2f}x")
    old, new = policies
    for backend in ("torch", "onnx"):
        before, after = table[backend, old], table[backend, new]
        print(f"{backend}: new / old policy  idle p50 {after['idle'][0] / before['idle'][0]:.2f}x, "
              f"p99 {after['idle'][1] / before['idle'][1]:.2f}x;  loaded p50 "
              f"{after['loaded'][0] / before['loaded'][0]:.2f}x, p99 {after['loaded'][1] / before['loaded'][1]:.2f}x"
              f"  (target: new loaded within 1.5x of new idle: "
              f"{'met' if after['loaded'][1] <= 1.5 * after['idle'][1] and after['loaded'][0] <= 1.5 * after['idle'][0] else 'NOT met'})")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--load-repeats", type=int, default=100)
    parser.add_argument("--skip-fcn", action="store_true")
    parser.add_argument("--skip-load", action="store_true")
    parser.add_argument("--compare-model", type=Path, default=None, metavar="OLD.pt",
                        help="also time this model (e.g. the previous shipped one) in the same run, for the ratio")
    parser.add_argument("--num-threads", type=int, default=None, metavar="N",
                        help="network threads of the table's Segmenters (default: binseg's, half the cores)")
    args = parser.parse_args()

    from binseg.segment import Segmenter

    points = simulated_scan()
    finite = np.isfinite(points).all(axis=-1).sum()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; scan "
          f"{points.shape[0]}x{points.shape[1]}, {finite} valid points")
    results = {}
    for backend in ("torch", "onnx"):  # each named: the default, auto, is onnx where onnxruntime is installed
        # The default tracks the bin (a detection in the first scan, a check in each later one); "detect" finds
        # it afresh in every scan (track_bin=False), as a scan of a new cell or a moved bin costs.
        # " plain": every point its pixel's label (refine_edges=False), for what the edge refinement costs.
        # " axes": the grid on the world's axes (align_grid=False), for what turning the scan along its bin costs.
        for name, track, refine, align in (("", True, True, True), (" detect", False, True, True),
                                           (" plain", True, False, True), (" axes", True, True, False)):
            segmenter = Segmenter.load(args.model, backend=backend, track_bin=track, refine_edges=refine,
                                       align_grid=align, num_threads=args.num_threads)
            results[backend + name] = time_segmenter(segmenter, points, args.repeats)
    info = segmenter.info
    print(f"model: {info.get('arch')} {info.get('hyper')} frame {segmenter.preprocess_config.frame_size}, "
          f"pixel size rule {segmenter.preprocess_config.pixel_size_rule} from "
          f"{segmenter.preprocess_config.pixel_size * 1e3:g} mm; median of {args.repeats} runs; network threads "
          f"{args.num_threads or 'default'}\n")
    stages = list(results["torch"])
    print(f"{'stage (ms)':<16}" + "".join(f"{b:>14}" for b in results))
    for stage in stages:
        print(f"{stage:<16}" + "".join(f"{results[b].get(stage, float('nan')):14.1f}" for b in results))
    for backend, row in results.items():
        total = row["segment_total"]
        print(f"{backend}: whole pipeline {total:.1f} ms = {total / PAPER_MS:.2f}x the paper's 80 ms network-only "
              f"GPU time (target < 100 ms on this CPU: {'met' if total < 100 else 'NOT met'})")
    print(f"localization (as the model recommends): {'on' if segmenter.localize else 'off'}")
    for backend in ("torch", "onnx"):
        aligned, axes = results[backend], results[backend + " axes"]
        print(f"{backend}: the grid along the bin (the default) / on the world's axes: turn "
              f"{aligned.get('turn', 0.0):.1f} ms, whole pipeline {aligned['segment_total']:.1f} / "
              f"{axes['segment_total']:.1f} ms = {aligned['segment_total'] / axes['segment_total']:.2f}x")
    for backend in ("torch", "onnx"):
        refined, plain = results[backend], results[backend + " plain"]
        print(f"{backend}: edge points refined (the default) / every point its pixel's label: back to points "
              f"{refined['back_map']:.1f} / {plain['back_map']:.1f} ms, whole pipeline "
              f"{refined['segment_total'] / plain['segment_total']:.2f}x")
    if args.compare_model is not None:
        # Each model as `segment` runs it (its own localization recommendation), one after the other, same scan.
        from binseg.localization import Cell, detect_bin

        # A fixed cell measured once (`binseg cell`, here from this scan): no detection per scan.
        cell = Cell.from_detection(detect_bin(points))
        pair = {"new": Segmenter.load(args.model, backend="torch"),
                "old": Segmenter.load(args.compare_model, backend="torch"),
                "new_cell": Segmenter.load(args.model, backend="torch", cell=cell),
                "new_detect": Segmenter.load(args.model, backend="torch", track_bin=False),
                "new_default": Segmenter.load(args.model)}
        medians = {name: time_segmenter(seg, points, args.repeats)["segment_total"] for name, seg in pair.items()}
        print(f"torch whole pipeline with a measured cell (--cell, no detection per scan): new "
              f"{medians['new_cell']:.1f} ms; new with a cell / old = {medians['new_cell'] / medians['old']:.2f}x")
        print(f"torch whole pipeline, the bin detected in every scan (--no-track): new {medians['new_detect']:.1f} ms; "
              f"new detecting / old = {medians['new_detect'] / medians['old']:.2f}x")
        print(f"torch whole pipeline: new {medians['new']:.1f} ms (localize {'on, bin tracked' if pair['new'].localize else 'off'})"
              f", old {args.compare_model} {medians['old']:.1f} ms (localize "
              f"{'on' if pair['old'].localize else 'off'}); new / old = {medians['new'] / medians['old']:.2f}x "
              f"(target: new <= 50 ms: {'met' if medians['new'] <= 50 else 'NOT met'})")
        print(f"the default backend ({pair['new_default'].backend}), bin tracked: new {medians['new_default']:.1f} ms "
              f"(target <= 50 ms: {'met' if medians['new_default'] <= 50 else 'NOT met'})")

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


    if not args.skip_load:
        latency_under_load(args.model, points, args.load_repeats)


if __name__ == "__main__":
    main()
