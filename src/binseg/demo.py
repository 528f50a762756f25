"""`binseg demo`: simulate one fresh bin, segment it with the (shipped) model, compare with the exact labels.

The scan goes through Segmenter.segment, the path `binseg segment` takes, and the printed mean IoU is the
point mean IoU of its labels against the simulator's truth on the measured points."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.types import IGNORE, WORKPIECE


def _fresh_scan(seed: int):
    """One randomized scene (docs/SIMULATION.md: procedural bin, surroundings, sensor and camera drawn from
    the seed), cropped to the bin as a bin that fills a real sensor's view is; returns (scan, bin, part)."""
    from binseg.io.layout import crop_to_roi
    from binseg.simulation import list_workpieces, simulate_scene

    rng = np.random.default_rng(seed)
    workpiece = str(rng.choice(list(list_workpieces())))
    # 30-70 parts: a realistic fill that settles in seconds (a full bin of small parts takes a minute).
    num_parts = int(rng.integers(30, 71))
    scans = simulate_scene(workpiece=workpiece, num_parts=num_parts, seed=seed, scans_per_scene=1,
                           resolution=384, randomize=True, crop_to_bin=True)
    factors = scans[-1].meta["factors"]
    bin_name = f"{factors.get('bin_style', 'procedural')} bin, {factors.get('sensor', '?')} sensor"
    return crop_to_roi(scans[-1]), bin_name, workpiece


def score_against_truth(labels: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, int]:
    """(2, 2) point confusion of predicted labels against the truth on the measured points (truth != IGNORE),
    and the number of measured points."""
    from binseg.evaluation.metrics import confusion_matrix

    truth = np.asarray(truth).reshape(-1)
    measured = truth != IGNORE
    return confusion_matrix(np.asarray(labels).reshape(-1)[measured], truth[measured]), int(measured.sum())


def run_demo(*, out: Path, seed: int | None = None, model: Path | None = None, backend: str = "auto",
             segmenter=None) -> dict:
    """Simulate, segment, score and write; returns the report's ground_truth record.

    segmenter : a ready binseg.segment.Segmenter (default: Segmenter.load(model, backend=backend)).
    """
    from binseg.evaluation.metrics import iou_per_class, mean_iou
    from binseg.io.layout import DEMO_TRUTH_FILE, SEGMENT_FILES
    from binseg.io.outputs import segmentation_outputs, write_outputs
    from binseg.pictures import for_display, overlay_labels, side_by_side, write_png
    from binseg.projection import labels_to_cells
    from binseg.segment import Segmenter

    if seed is not None and not 0 <= seed < 2 ** 32:
        raise InputError(f"--seed must be an integer in 0 .. {2 ** 32 - 1}, got {seed}")
    seed = int(np.random.SeedSequence().entropy % 1_000_000) if seed is None else seed
    segmenter = segmenter or Segmenter.load(model, backend=backend)
    start = time.perf_counter()
    scan, bin_name, workpiece = _fresh_scan(seed)
    simulate_s = time.perf_counter() - start
    print(f"simulated a randomized scene ({bin_name}) with "
          f"{scan.meta.get('num_dropped', scan.meta.get('num_parts'))} x '{workpiece}' (seed {seed}) in "
          f"{simulate_s:.1f} s")
    # Warm-up: the first call pays one-off allocations. It leaves the tracked bin alone, so the call shown
    # detects the bin, as a cell's first scan does.
    segmenter.segment(scan.points, track=False)
    result = segmenter.segment(scan.points)
    confusion, num_measured = score_against_truth(result.labels, scan.labels)
    iou = iou_per_class(confusion)
    timings = {k: round(v, 1) for k, v in result.timings_ms.items()}
    outputs = segmentation_outputs(scan.points, result, input_name=f"simulated seed {seed}",
                                   model_info=segmenter.info, timings_ms=timings)
    truth_record = {"point_mean_iou": mean_iou(confusion), "point_iou": {"background": float(iou[0]),
                                                                           "workpiece": float(iou[1])},
                    "point_confusion": confusion.tolist(), "bin": bin_name, "workpiece": workpiece, "seed": seed}
    outputs[SEGMENT_FILES["report"]]["ground_truth"] = truth_record
    write_outputs(out, outputs)
    # Ground truth beside the prediction, for a person (truth on the measured cells; holes show no label).
    prepared = result.prepared
    truth_cells = labels_to_cells(scan.labels.reshape(-1), prepared.depth_map) == WORKPIECE
    write_png(out / DEMO_TRUTH_FILE,
              for_display(side_by_side([overlay_labels(prepared.filled, truth_cells),
                                        overlay_labels(prepared.filled, result.cell_mask)])))
    print(f"mean IoU against the simulator's exact labels: {mean_iou(confusion):.2%} "
          f"(background {iou[0]:.2%}, workpiece {iou[1]:.2%}) over {num_measured} measured points")
    print("time per stage (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    print(f"wrote {', '.join(sorted(outputs))} and {DEMO_TRUTH_FILE} (left: truth, right: binseg) to {out}")
    return truth_record


def _run_demo(args) -> int:
    run_demo(out=args.out, seed=args.seed, model=args.model, backend=args.backend)
    return 0


def register(subparsers) -> None:
    from binseg.segment import BACKENDS

    parser = subparsers.add_parser("demo", help="simulate a fresh bin, segment it, print IoU and timings")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--seed", type=int, default=None, help="scene seed, 0 .. 2**32-1 (default: a fresh one)")
    parser.add_argument("--model", type=Path, default=None, help="model (default: the shipped model)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto")
    parser.set_defaults(handler=_run_demo)
