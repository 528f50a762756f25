"""Point mean IoU of a model with the edge points refined at several height and distance scales, against
every point taking its pixel's label (binseg.projection.edges), on labelled datasets.

    .venv/bin/python benchmarks/edge_points.py data/model/test/* [--model M] [--heights 1,2,3,5]
        [--distances 1,1.5]

Without dataset folders, eight randomized scans are simulated under out/benchmark-data (once) and used.

Each scan is segmented once as `segment` does (its own bin detection) with the refinement off; then the
refinement runs on that answer at every pair of scales. Prints one row per pair: the pooled point mean IoU,
its gain over the plain labels, and the refinement's median time per scan. The shipped scales
(EDGE_HEIGHT_SCALE, EDGE_DISTANCE_SCALE) were chosen with this script on simulated sets (docs/MODEL.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path, nargs="*",
                        help="dataset folders (binseg simulate / autolabel output; default: a small randomized set "
                             "simulated here)")
    parser.add_argument("--model", type=Path, default=None, help="checkpoint or .onnx (default: shipped)")
    parser.add_argument("--heights", default="1,2,3,5", help="height scales, mm, comma-separated")
    parser.add_argument("--distances", default="1,1.5", help="distance scales, pixels, comma-separated")
    args = parser.parse_args()
    if not args.data:
        from _sample_data import randomized_group

        args.data = sorted(randomized_group().iterdir())

    from binseg.evaluation.metrics import confusion_matrix, point_truth, summarize_confusion
    from binseg.projection.edges import EDGE_DISTANCE_SCALE, EDGE_HEIGHT_SCALE, refine_edge_labels
    from binseg.segment import Segmenter
    from binseg.training.dataset import list_scan_sources
    from binseg.types import BACKGROUND, WORKPIECE

    pairs = [(float(h) / 1000, float(d)) for h in args.heights.split(",") for d in args.distances.split(",")]
    segmenter = Segmenter.load(args.model, refine_edges=False)
    plain = np.zeros((2, 2), np.int64)
    refined = {pair: np.zeros((2, 2), np.int64) for pair in pairs}
    seconds = {pair: [] for pair in pairs}
    sources = list_scan_sources(args.data)
    for source in sources:
        cloud = source.read().to_cloud()
        result = segmenter.segment(cloud, track=False)
        truth = point_truth(cloud)
        plain += confusion_matrix(result.labels.reshape(-1), truth)
        prepared = result.prepared
        decided = prepared.framing.cells_in_frame()
        for height, distance in pairs:
            start = time.perf_counter()
            labels = refine_edge_labels(result.labels.reshape(-1), result.cell_mask, prepared.depth_map,
                                        prepared.filled, cloud.points, decided=decided, height_scale=height,
                                        distance_scale=distance)
            if result.region is not None:  # as pipeline.frame_mask_to_region_labels: nothing outside the interior
                changed = np.flatnonzero((labels == WORKPIECE) & (result.labels.reshape(-1) != WORKPIECE))
                labels[changed[~result.region.interior_mask(cloud.points[changed])]] = BACKGROUND
            seconds[height, distance].append(time.perf_counter() - start)
            refined[height, distance] += confusion_matrix(labels, truth)
    base = 100 * summarize_confusion(plain)["mean_iou"]
    print(f"model: {segmenter.info.get('path')}; {len(sources)} scans from {', '.join(str(d) for d in args.data[:3])}"
          f"{' ...' if len(args.data) > 3 else ''}\n")
    print("| height scale (mm) | distance scale (pixels) | point mean IoU | gain | ms per scan |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    print(f"| (every point its pixel's label) | | {base:.2f} % | | |")
    for pair in pairs:
        value = 100 * summarize_confusion(refined[pair])["mean_iou"]
        shipped = " (shipped)" if pair == (EDGE_HEIGHT_SCALE, EDGE_DISTANCE_SCALE) else ""
        print(f"| {pair[0] * 1e3:g}{shipped} | {pair[1]:g} | {value:.2f} % | {value - base:+.2f} | "
              f"{1e3 * np.median(seconds[pair]):.1f} |")


if __name__ == "__main__":
    main()
