"""The paper's way for a new cell, measured leave-one-out on the shared real scans: fine-tune a model on the
cell's own labelled scans (`binseg train --init-from`), then segment a scan it never saw.

    .venv/bin/python benchmarks/real_finetune.py [--model M] [--data ../shared/real/phoxi] [--minutes 4]
        [--val SIM_DATASET] [--work DIR]

For each scan k of --data: the other scans, with their masks as labels (for a new cell: `binseg autolabel`
against empty-bin scans, corrected in `binseg label-editor`), fine-tune --model (default: the shipped model)
for --minutes. The checkpoint is chosen on --val, simulated scans that are not the held-out scan, so
scan k is never seen, not even to pick the checkpoint. Then scan k is segmented whole (no box given), as
benchmarks/real.py does. Prints a markdown table: per held-out scan, point mean IoU before and after.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _write_scan_dataset(scan, folder: Path) -> Path:
    from binseg.io.layout import Scan, write_dataset_info, write_scan

    if (folder / "scans" / "000000" / "scan.json").is_file():
        return folder
    write_dataset_info(folder, {"name": folder.name, "source": "real", "kind": "real"})
    write_scan(folder, 0, Scan(points=scan.points, labels=scan.labels, meta={"label_source": "mask"}))
    return folder


def _point_miou(segmenter, scan) -> float:
    from binseg.evaluation.metrics import confusion_matrix, iou_per_class

    labels = segmenter(scan.points)
    background, workpiece = iou_per_class(confusion_matrix(labels.reshape(-1), scan.labels.reshape(-1)))
    return (background + workpiece) / 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "src" / "binseg" / "models" / "default.pt")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "real" / "phoxi")
    parser.add_argument("--val", type=Path, nargs="+", default=None,
                        help="simulated dataset(s) for checkpoint selection (default: make 4 randomized scans)")
    parser.add_argument("--minutes", type=float, default=4.0, help="fine-tuning time per held-out scan")
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--work", type=Path, default=REPO / "data" / "real_finetune")
    args = parser.parse_args()
    if not args.data.exists():
        raise SystemExit(f"real scans not found at {args.data}: pass --data DIR (a dataset or a PhoXi folder)")

    from binseg.io.layout import list_scan_dirs, read_dataset_scans
    from binseg.network.checkpoint import load_checkpoint
    from binseg.segment import Segmenter

    binseg = [sys.executable, "-m", "binseg.cli"]
    scans = read_dataset_scans(args.data)
    args.work.mkdir(parents=True, exist_ok=True)
    real = [_write_scan_dataset(scan, args.work / f"real_{scan.name}") for scan in scans]
    val = args.val
    if val is None:
        val = [args.work / "val_sim"]
        subprocess.run(binseg + ["simulate", "--randomize", "--out", str(val[0]), "--workpiece", "random",
                                 "--seed", "7001", "--scans", "4", "--resolution", "256", "--no-pictures"],
                       check=True)
    split = args.work / "val_scans.txt"
    split.write_text("".join(f"{Path(v).name}/{d.name}\n" for v in val for d in list_scan_dirs(Path(v))))
    loaded = load_checkpoint(args.model)
    shipped = Segmenter.from_loaded(loaded, track_bin=False)  # each scan on its own detection, as real.py
    hyper_flags = [f"--hyper={name}={json.dumps(value)}" for name, value in loaded.hyper.items()]
    preprocess = loaded.preprocess
    rows = []
    for k, scan in enumerate(scans):
        run = args.work / f"run_without_{scan.name}"
        train = [str(d) for j, d in enumerate(real) if j != k] + [str(v) for v in val]
        if not (run / "best.pt").is_file():
            subprocess.run(binseg + ["train", *train, "--out", str(run), "--init-from", str(args.model),
                                     "--arch", loaded.arch, *hyper_flags,
                                     "--frame-size", str(preprocess.frame_size),
                                     "--pixel-size", f"{preprocess.pixel_size * 1000:g}",
                                     "--pixel-size-rule", preprocess.pixel_size_rule,
                                     "--height-input", preprocess.height_input,
                                     "--input-channels", ",".join(preprocess.input_channels),
                                     "--split-file", str(split), "--lr", str(args.lr), "--batch-size", "2",
                                     "--crop-size", "160", "--max-minutes", str(args.minutes), "--gain", "0",
                                     "--tilt", "0.1", "--no-progress", "--no-calibrate"], check=True)
        # Localized as the given model recommends, and with its decision margin, before and after (a fine-tuned
        # checkpoint carries the recommendation to localize; --no-calibrate: the margin is the given model's).
        tuned = Segmenter.load(run / "best.pt", localize=shipped.localize, decision_margin=shipped.decision_margin,
                               track_bin=False)
        last = Segmenter.load(run / "last.pt", localize=shipped.localize, decision_margin=shipped.decision_margin,
                              track_bin=False)
        rows.append((scan.name, _point_miou(shipped, scan), _point_miou(tuned, scan), _point_miou(last, scan)))
    print(f"\nmodel: {args.model}; fine-tuned {args.minutes:g} min per held-out scan on the other "
          f"{len(scans) - 1} real scans (lr {args.lr:g}); checkpoint chosen on {len(val)} simulated dataset(s)\n")
    print(f"localization: {'on' if shipped.localize else 'off'} (as the model recommends), decision margin "
          f"{shipped.decision_margin:g} (the model's), before and after\n")
    print("| held-out scan | point mean IoU, model as given | fine-tuned, checkpoint chosen on simulated scans | "
          "fine-tuned, last checkpoint |")
    print("| --- | ---: | ---: | ---: |")
    for name, before, best, final in rows:
        print(f"| {name} | {before:.2%} | {best:.2%} | {final:.2%} |")
    means = [np.mean([r[i] for r in rows]) for i in (1, 2, 3)]
    print(f"| **mean** | **{means[0]:.2%}** | **{means[1]:.2%}** | **{means[2]:.2%}** |")


if __name__ == "__main__":
    main()
