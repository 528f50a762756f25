"""The paper's Table II on simulated bins: pose errors, detection counts and time per scene, three ways.

    PYTHONPATH=src python benchmarks/table2.py --workpieces plate_holes --scenes 1

Per workpiece, seeded euro_quarter scenes (phoxi noise, 512 px, two fill levels per drop sequence) are
searched (a) in the whole cloud (OpenCV PPF seeds), (b) in the points the shipped model segments as
workpiece, (c) in the exact workpiece labels (the upper bound). All timings come from this one run;
segmentation time is included in (b). PPF training (once per CAD model) is reported apart.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from binseg.pose import PoseEstimator, part_model_from_mesh, score_detections
from binseg.simulation import simulate_scene
from binseg.simulation.workpieces import resolve_workpiece

#: A part counts as visible (for recall) with at least this many returned points.
MIN_VISIBLE_POINTS = 300


def _run(estimator, scan, mask, extra_ms=0.0):
    start = time.perf_counter()
    result = estimator.detect(scan.points, workpiece_mask=mask, max_poses=10)
    elapsed = (time.perf_counter() - start) * 1e3 - result.timings_ms.get("ppf_train_once", 0.0) + extra_ms
    true = [np.asarray(p["T_world_from_part"]) for p in scan.meta["parts"]]
    counts = np.bincount(scan.instances.reshape(-1)[np.isfinite(scan.points.reshape(-1, 3)).all(1)],
                         minlength=len(true) + 1)
    visible = [counts[k + 1] >= MIN_VISIBLE_POINTS for k in range(len(true))]
    score = score_detections(estimator.model, [d.T_world_from_part for d in result.detections], true, visible=visible)
    return score, elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workpieces", type=str, default="plate_holes,washer,t_plate,flange,gear_shaft,ring_screw")
    parser.add_argument("--scenes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no-model", action="store_true", help="skip the shipped segmentation model")
    args = parser.parse_args()
    segmenter = None
    if not args.no_model:
        from binseg.segment import Segmenter

        segmenter = Segmenter.load()
    rows = []
    for name in args.workpieces.split(","):
        part = resolve_workpiece(name)
        model = part_model_from_mesh(part.vertices, part.faces, name=name)
        estimator = PoseEstimator(model)
        totals = {}
        for scene in range(args.scenes):
            scans = simulate_scene(bin="euro_quarter", workpiece=name, noise="phoxi", seed=args.seed + scene,
                                   resolution=512, scans_per_scene=2)
            for scan in scans:
                ways = {"whole cloud": (None, 0.0), "exact labels": (scan.labels == 1, 0.0)}
                if segmenter is not None:
                    start = time.perf_counter()
                    labels = segmenter(scan.points)
                    ways["segmented (shipped model)"] = (labels == 1, (time.perf_counter() - start) * 1e3)
                for way, (mask, extra) in ways.items():
                    score, elapsed = _run(estimator, scan, mask, extra)
                    totals.setdefault(way, []).append((score, elapsed))
        for way, results in totals.items():
            matched = [m for score, _ in results for m in score.matches if m.part is not None]
            correct = [m for m in matched if m.is_correct]
            rows.append((name, way,
                         np.mean([m.position_error for m in matched]) * 1e3 if matched else np.nan,
                         np.mean([m.orientation_error for m in matched]) if matched else np.nan,
                         np.median([m.position_error for m in correct]) * 1e3 if correct else np.nan,
                         np.median([m.orientation_error for m in correct]) if correct else np.nan,
                         sum(s.num_correct for s, _ in results), sum(s.num_wrong for s, _ in results),
                         sum(s.num_phantom for s, _ in results), sum(s.num_visible for s, _ in results),
                         np.mean([t for _, t in results]) / 1e3))
        print(f"{name}: PPF training {estimator._ppf_train_ms / 1e3:.1f} s (once per model)", flush=True)
    print("\n| workpiece | search | mean pos. err. (mm) | mean orient. err. (deg) | median pos. / orient. of correct "
          "| correct | wrong | phantom | visible parts | s / scene |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, way, pos, ori, mpos, mori, c, w, p, v, t in rows:
        print(f"| {name} | {way} | {pos:.1f} | {ori:.1f} | {mpos:.1f} mm / {mori:.1f} deg | {c} | {w} | {p} | {v} | {t:.2f} |")


if __name__ == "__main__":
    main()
