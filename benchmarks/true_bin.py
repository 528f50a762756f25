"""How much a model loses to bin detection: point mean IoU on randomized simulated scans with the bin it
detects, and with the true bin (the scan's recorded bin_truth) given instead.

    .venv/bin/python benchmarks/true_bin.py [DATASET_GROUP ...] [--model M]

Without a DATASET_GROUP, eight randomized scans are simulated under out/benchmark-data (once) and used.

DATASET_GROUP: a folder of binseg datasets (e.g. data/model/u/test: every DATASET/scans/NNNNNN inside). Each
scan with a bin in its truth is segmented twice as `segment` would: with its own detection, and with
region = the true interior (its rim outline, floor plane and a 2 cm roi margin). Prints pooled point mean
IoU for both, and for the scans whose detection benchmarks/localization.py's judge accepts (floor within
1 degree and 5 mm, outline within 1 cm on the rim the scan sees) and for the rest.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

#: Margin of the true interior's roi, metres (a BinDetection's own roi has one too).
TRUE_ROI_MARGIN = 0.02


def true_region(truth: dict):
    """A BinDetection of the true bin (binseg.simulation.truth.read_bin_truth layout)."""
    from binseg.localization.bin import BinDetection

    rim = np.asarray(truth["inner_rim_polygon_xy"], dtype=np.float64)
    low, high = rim.min(axis=0) - TRUE_ROI_MARGIN, rim.max(axis=0) + TRUE_ROI_MARGIN
    return BinDetection(kind="bin", floor_plane=np.asarray(truth["floor_plane"], dtype=np.float64),
                        support_plane=None, inner_polygon_xy=rim,
                        floor_polygon_xy=np.asarray(truth["inner_floor_polygon_xy"], dtype=np.float64),
                        rim_z=float(truth["rim_z"]), floor_z=float(truth["floor_z"]),
                        roi=(float(low[0]), float(high[0]), float(low[1]), float(high[1])))


def main() -> None:
    from _sample_data import parse_group_arguments

    args = parse_group_arguments(__doc__.splitlines()[0], lambda parser: parser.add_argument(
        "--per-scan", action="store_true",
        help="also a table of every scan: point mean IoU with each bin and the detection's errors"))
    sys.path.insert(0, str(Path(__file__).parent))
    from localization import judge

    from binseg.evaluation.metrics import confusion_matrix, iou_per_class
    from binseg.io.layout import read_scan
    from binseg.segment import Segmenter
    from binseg.simulation.truth import read_bin_truth

    segmenter = Segmenter.load(args.model, track_bin=False)
    totals = {name: np.zeros((2, 2), np.int64) for name in
              ("detected", "true bin", "detected, detection right", "detected, detection wrong")}
    counts = {"right": 0, "wrong": 0}
    rows = []
    for group in args.groups:
        for folder in sorted(group.glob("*/scans/*")):
            if not (folder / "scan.json").is_file():
                continue
            scan = read_scan(folder)
            if "bin_truth" not in scan.meta:
                continue
            truth = read_bin_truth(scan.meta)
            if truth["kind"] != "bin":
                continue
            labels = scan.labels.reshape(-1)
            detected = segmenter.segment(scan.points)
            verdict = judge(detected.region, truth, scan.points) if detected.region is not None else None
            right = verdict is not None and verdict[0]
            confusion = confusion_matrix(detected.labels.reshape(-1), labels)
            totals["detected"] += confusion
            totals["detected, detection right" if right else "detected, detection wrong"] += confusion
            counts["right" if right else "wrong"] += 1
            given = segmenter.segment(scan.points, region=true_region(truth))
            given_confusion = confusion_matrix(given.labels.reshape(-1), labels)
            totals["true bin"] += given_confusion
            rows.append((np.mean(iou_per_class(confusion)), np.mean(iou_per_class(given_confusion)),
                         folder.relative_to(group.parent.parent), verdict))
    print(f"model: {segmenter.info.get('path')}; {sum(counts.values())} scans with a bin "
          f"({counts['right']} detected right, {counts['wrong']} not)\n")
    print("| bin | pooled point mean IoU |\n| --- | ---: |")
    for name, total in totals.items():
        print(f"| {name} | {np.mean(iou_per_class(total)):.2%} |")
    if args.per_scan:
        print("\n| scan | detected bin | true bin | gain | kind, floor deg, floor mm, outline mm |\n"
              "| --- | ---: | ---: | ---: | --- |")
        for detected_iou, true_iou, name, verdict in sorted(rows, key=lambda row: row[0] - row[1]):
            errors = "no region" if verdict is None else (
                f"{'ok' if verdict[0] else 'FAIL'}, {verdict[1]:.2f}, {1000 * verdict[2]:.1f}, {1000 * verdict[3]:.0f}")
            print(f"| {name} | {detected_iou:.2%} | {true_iou:.2%} | {100 * (true_iou - detected_iou):+.1f} | {errors} |")


if __name__ == "__main__":
    main()
