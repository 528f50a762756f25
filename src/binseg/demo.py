"""`binseg demo`: simulate one fresh bin, segment it with the (shipped) model, compare with the exact labels."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from binseg.types import IGNORE, WORKPIECE


def _fresh_scan(seed: int):
    from binseg.simulation import list_bins, list_workpieces, simulate_scene

    rng = np.random.default_rng(seed)
    bins = [name for name in list_bins() if "damaged" not in name]
    workpieces = list(list_workpieces())
    bin_name = str(rng.choice(bins))
    workpiece = str(rng.choice(workpieces))
    from binseg.io.layout import crop_to_roi

    # 30-70 parts: a realistic fill that settles in seconds (a full bin of small parts takes a minute).
    num_parts = int(rng.integers(30, 71))
    scans = simulate_scene(bin=bin_name, workpiece=workpiece, num_parts=num_parts, noise="phoxi", seed=seed,
                           scans_per_scene=1, crop_to_bin=True)
    # A cell crops its scans to the bin; so does the simulator's region of interest (the floor around the
    # bin becomes missing points, labelled background).
    return crop_to_roi(scans[-1]), bin_name, workpiece


def run_demo(*, out: Path, seed: int | None = None, model: Path | None = None, backend: str = "torch") -> int:
    from binseg.commands import segmentation_outputs, write_outputs
    from binseg.evaluation.metrics import confusion_matrix, iou_per_class, mean_iou
    from binseg.pictures import for_display, overlay_labels, side_by_side, write_png
    from binseg.projection import labels_to_cells
    from binseg.segment import Segmenter

    seed = int(np.random.SeedSequence().entropy % 1_000_000) if seed is None else seed
    start = time.perf_counter()
    scan, bin_name, workpiece = _fresh_scan(seed)
    simulate_s = time.perf_counter() - start
    print(f"simulated bin '{bin_name}' with {scan.meta.get('num_dropped', scan.meta.get('num_parts'))} x "
          f"'{workpiece}' (seed {seed}, phoxi noise) in {simulate_s:.1f} s")
    segmenter = Segmenter.load(model, backend=backend)
    segmenter.segment(scan.points)  # warm-up: the first call pays one-off allocations
    result = segmenter.segment(scan.points)
    truth = scan.labels.reshape(-1)
    predicted = result.labels.reshape(-1)
    measured = truth != IGNORE
    point_confusion = confusion_matrix(predicted[measured], truth[measured])
    prepared = result.prepared
    timings = {k: round(v, 1) for k, v in result.timings_ms.items()}
    outputs = segmentation_outputs(scan.points, result, input_name=f"simulated seed {seed}",
                                   model_info=segmenter.info, timings_ms=timings)
    iou = iou_per_class(point_confusion)
    outputs["report.json"]["ground_truth"] = {"point_mean_iou": mean_iou(point_confusion),
                                              "point_iou": {"background": float(iou[0]), "workpiece": float(iou[1])},
                                              "bin": bin_name, "workpiece": workpiece, "seed": seed}
    write_outputs(out, outputs)
    # Ground truth beside the prediction, for a person (truth on the measured cells; holes show no label).
    truth_cells = labels_to_cells(truth, prepared.depth_map) == WORKPIECE
    write_png(out / "truth_vs_prediction.png",
              for_display(side_by_side([overlay_labels(prepared.filled, truth_cells),
                                        overlay_labels(prepared.filled, result.cell_mask)])))
    print(f"mean IoU against the simulator's exact labels: {mean_iou(point_confusion):.2%} "
          f"(background {iou[0]:.2%}, workpiece {iou[1]:.2%}) over {measured.sum()} measured points")
    print("time per stage (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    print(f"wrote {', '.join(sorted(outputs))} and truth_vs_prediction.png (left: truth, right: binseg) to {out}")
    return 0
