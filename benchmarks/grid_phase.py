"""How much a model's labels depend on the grid's phase: each randomized test scan is segmented with its own bin
detection, the detection's roi shifted by a fraction of a pixel, and the labels of the shifted grids voted.

    .venv/bin/python benchmarks/grid_phase.py [DATASET_GROUP ...] [--model M]

Without a DATASET_GROUP, eight randomized scans are simulated under out/benchmark-data (once) and used.

DATASET_GROUP: a folder of binseg datasets (e.g. data/model/u/test). Prints the pooled point mean IoU per shift,
of a majority vote over the first 3 and all 5 shifted grids (3 or 5 network passes), and the per-scan spread
(largest minus smallest point mean IoU over the shifts).
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Shifts of the roi's origin, metres (the shipped model's pixels are 2-4 mm).
SHIFTS = ((0.0, 0.0), (0.001, 0.0), (0.0, 0.001), (0.001, 0.001), (0.0005, 0.0015))


def main() -> None:
    from _sample_data import parse_group_arguments

    args = parse_group_arguments(__doc__.splitlines()[0])

    from binseg.evaluation.metrics import confusion_matrix, iou_per_class
    from binseg.io.layout import read_scan
    from binseg.localization import detect_bin
    from binseg.segment import Segmenter

    segmenter = Segmenter.load(args.model, track_bin=False)
    names = [f"shift {dx * 1000:.1f}, {dy * 1000:.1f} mm" for dx, dy in SHIFTS] + ["vote of 3", "vote of 5"]
    totals = {name: np.zeros((2, 2), np.int64) for name in names}
    spreads = []
    for group in args.groups:
        for folder in sorted(group.glob("*/scans/*")):
            if not (folder / "scan.json").is_file():
                continue
            scan = read_scan(folder)
            detection = detect_bin(scan.points)
            if not detection.is_bin:
                continue
            truth = scan.labels.reshape(-1)
            x_min, x_max, y_min, y_max = detection.roi
            labels, scores = [], []
            for name, (dx, dy) in zip(names, SHIFTS):
                region = dataclasses.replace(detection, roi=(x_min + dx, x_max + dx, y_min + dy, y_max + dy))
                predicted = segmenter.segment(scan.points, region=region).labels.reshape(-1)
                confusion = confusion_matrix(predicted, truth)
                totals[name] += confusion
                scores.append(np.mean(iou_per_class(confusion)))
                labels.append(predicted.astype(np.int32))
            for count in (3, 5):
                voted = (np.sum(labels[:count], axis=0) * 2 > count).astype(np.uint8)
                totals[f"vote of {count}"] += confusion_matrix(voted, truth)
            spreads.append(max(scores) - min(scores))
    print(f"model: {segmenter.info.get('path')}; {len(spreads)} scans with a bin found\n")
    print("| grid | pooled point mean IoU |\n| --- | ---: |")
    for name, total in totals.items():
        print(f"| {name} | {np.mean(iou_per_class(total)):.2%} |")
    spreads = 100 * np.asarray(spreads)
    print(f"\nper-scan spread over the shifts: median {np.median(spreads):.2f}, mean {spreads.mean():.2f}, "
          f"largest {spreads.max():.2f} points")


if __name__ == "__main__":
    main()
