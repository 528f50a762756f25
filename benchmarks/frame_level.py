"""Clouds from a tilted camera with no extrinsics: randomized simulated scans written in their camera's frame and
read back with `--frame camera` (flipped z up only) and `--frame level` (then levelled on the largest plane facing
up, binseg.io.camera.level_transform), segmented by a model beside the same scans in the world frame (extrinsics
known). Prints pooled point mean IoU for the three, over all scans and over those tilted more than 15 degrees.

    .venv/bin/python benchmarks/frame_level.py [DATASET_GROUP ...] [--model M]

Without a DATASET_GROUP, eight randomized scans are simulated under out/benchmark-data (once) and used.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

FRAMES = ("world", "camera", "level")


def main() -> None:
    from _sample_data import parse_group_arguments

    args = parse_group_arguments(__doc__.splitlines()[0])

    from binseg.evaluation.metrics import confusion_matrix, iou_per_class
    from binseg.io.clouds import read_cloud
    from binseg.io.layout import read_scan
    from binseg.segment import Segmenter

    segmenter = Segmenter.load(args.model, track_bin=False)
    totals = {(frame, tilted): np.zeros((2, 2), np.int64) for frame in FRAMES for tilted in (False, True)}
    counts = {False: 0, True: 0}
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "camera_frame.npy"
        for group in args.groups:
            for scan_folder in sorted(group.glob("*/scans/*")):
                if not (scan_folder / "scan.json").is_file():
                    continue
                scan = read_scan(scan_folder)
                meta = json.loads((scan_folder / "scan.json").read_text())
                cam_from_world = np.linalg.inv(np.asarray(meta["camera"]["T_world_from_cam"], dtype=np.float64))
                flat = scan.points.reshape(-1, 3).astype(np.float64)
                np.save(path, (flat @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]).astype(np.float32)
                        .reshape(scan.points.shape))
                tilted = float(meta["factors"].get("tilt_deg") or 0.0) > 15.0
                counts[tilted] += 1
                for frame in FRAMES:
                    points = scan.points if frame == "world" else \
                        read_cloud(path, frame=frame).points.reshape(scan.points.shape)
                    labels = segmenter.segment(points).labels.reshape(-1)
                    totals[frame, tilted] += confusion_matrix(labels, scan.labels.reshape(-1))
    print(f"model: {segmenter.info.get('path')}; {sum(counts.values())} scans ({counts[True]} tilted > 15 degrees)\n")
    print("| frame | all scans | tilted > 15 degrees |\n| --- | ---: | ---: |")
    for frame in FRAMES:
        everything = totals[frame, False] + totals[frame, True]
        print(f"| {frame} | {np.mean(iou_per_class(everything)):.2%} | {np.mean(iou_per_class(totals[frame, True])):.2%} |")


if __name__ == "__main__":
    main()
