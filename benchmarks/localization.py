"""Bin detection: time per scan at 300k and 3M points, and accuracy on varied procedural scenes and on
randomized simulated scans.

    PYTHONPATH=src python benchmarks/localization.py [--scenes 30] [--sim 40 [--sim-cache DIR] [--sim-seed S]
        [--sim-resolution 320] [--frame-tilt DEG] [--close-view]] [--no-timing] [--reference OLD_BIN_PY]

Accuracy: floor plane within 1 degree and 5 mm (over the rim outline), interior outline (rim level)
within 1 cm (symmetric Hausdorff distance to the truth), and the right kind (bin / flat surface; a flat
surface is judged on its plane only). On simulated scans the outline is judged on the part of the rim
the scan sees (seen_rim_distance: a rim under a gripper, out of the sensor's range or under a part
standing over it can be placed by no detection); the whole-rim distance is printed beside it.
--scenes: random_tote_scene(seed), seeds 0..scenes-1 (binseg.localization.scenes).
--sim N: N randomized simulator scans (binseg.simulation, randomize=True, random parts, 320 x 320,
  (--sim-resolution) 4 scans a scene from two cameras per fill level, scene seeds SIM_SEED + s), judged against the
  "bin_truth" each scan records. --sim-cache keeps them (npz + json per scan) for reruns.
--frame-tilt DEG: the simulated scans and their truth turned DEG off level first (scenes.tilted_frame).
--close-view: the simulated scans from cameras closer than the whole rim needs (randomize.FACTORS["close_view"]).
--sim-parts N: N parts in each simulated bin when full (default: drawn per scene), e.g. 130 for bins heaped to the rim.
--reference FILE: another version of binseg/localization/bin.py (e.g. `git show main:src/binseg/localization/bin.py
  > /tmp/bin_main.py`), timed beside the current detect_bin on the same clouds (alternating, medians and their
  ratio) and judged on the same scenes: before/after in one run."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

from binseg.localization import detect_bin
from binseg.localization.scenes import (ToteScene, bin_truth, make_tote_scene, outline_distance, plane_errors,
                                       random_tote_scene, tilted_frame)

#: Seeds of the simulated benchmark scenes; the tests use other seeds.
SIM_SEED = 9000
SIM_RESOLUTION = 320
SIM_SCANS_PER_SCENE = 4


def _resample(points: np.ndarray, num: int, rng) -> np.ndarray:
    index = rng.integers(0, len(points), num)
    return (points[index] + rng.normal(0, 0.0003, (num, 3))).astype(np.float32)


def judge(detection, truth: dict, points: np.ndarray | None = None) -> tuple[bool, float, float, float]:
    """(within thresholds, floor angle deg, floor height error m, outline distance m) of a detection
    against a truth record (bin_truth layout, numpy or lists). With the scan's points, the outline is
    judged on the part of the rim the scan sees (seen_rim_distance); without, on all of it."""
    rim = np.asarray(truth["inner_rim_polygon_xy"] if truth["inner_rim_polygon_xy"] is not None else np.zeros((1, 2)))
    angle, height = plane_errors(detection.floor_plane, np.asarray(truth["floor_plane"]), rim)
    if truth["kind"] != "bin":
        return (detection.kind == "flat_surface" and angle < 1 and height < 0.005), angle, height, 0.0
    if not detection.is_bin:
        outline = float("inf")
    elif points is None:
        outline = outline_distance(detection.inner_polygon_xy, rim)
    else:
        outline = seen_rim_distance(detection.inner_polygon_xy, truth, points)[0]
    return (detection.is_bin and angle < 1 and height < 0.005 and outline < 0.01), angle, height, outline


#: The confidence summary: detections at least this confident, and what counts as far off (unusable for segment).
CONFIDENT, FAR_FLOOR, FAR_OUTLINE = 0.8, 0.02, 0.05

#: A truth rim point is seen when the scan holds a point within SEEN_RADIUS of it (XY) at rim height
#: (within SEEN_BAND below the rim top, or just above it).
SEEN_RADIUS, SEEN_BAND = 0.01, 0.03


def seen_rim_distance(polygon: np.ndarray, truth: dict, points: np.ndarray, *, step: float = 0.002) -> tuple[float, float]:
    """(distance m, seen share) between a detected outline and the part of the truth rim outline that the
    scan sees: a rim hidden under a gripper, out of the sensor's range or behind a part standing over it
    can be placed by no detection, so neither direction of the Hausdorff distance looks there: truth
    points count when seen, outline points when their nearest truth point is seen. All seen: the plain
    symmetric Hausdorff distance."""
    from scipy.spatial import cKDTree

    from binseg.localization.scenes import _densify

    rim = _densify(np.asarray(truth["inner_rim_polygon_xy"], dtype=np.float64), step)
    flat = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    flat = flat[np.isfinite(flat).all(axis=1)]
    plane = np.asarray(truth["floor_plane"], dtype=np.float64)
    depth = float(truth["rim_z"] - truth["floor_z"])
    height = flat @ plane[:3] + plane[3]
    top = flat[(height >= depth - SEEN_BAND) & (height <= depth + 0.01), :2]
    seen = (cKDTree(top).query(rim, distance_upper_bound=SEEN_RADIUS)[0] < SEEN_RADIUS) if len(top) \
        else np.zeros(len(rim), dtype=bool)
    if not seen.any():
        return float("nan"), 0.0
    outline = _densify(np.asarray(polygon, dtype=np.float64), step)
    to_truth, nearest = cKDTree(rim).query(outline)
    to_outline = cKDTree(outline).query(rim[seen])[0]
    judged = seen[nearest]
    distance = max(float(to_outline.max()), float(to_truth[judged].max()) if judged.any() else 0.0)
    return distance, float(seen.mean())


def simulated_scans(num: int, cache: Path | None, resolution: int = SIM_RESOLUTION, first_seed: int = SIM_SEED,
                    factors: dict | None = None, num_parts: int | None = None):
    """Yield (name, points (H, W, 3), truth dict, factors dict) for num randomized simulated scans (factors: fixed
    randomizer factors, e.g. {"close_view": True})."""
    from binseg.simulation import simulate_scene
    from binseg.simulation.truth import read_bin_truth

    num_scenes = -(-num // SIM_SCANS_PER_SCENE)
    count = 0
    for scene in range(num_scenes):
        suffix = "".join(f"_{key}-{value}" for key, value in sorted((factors or {}).items()))
        suffix += "" if num_parts is None else f"_parts-{num_parts}"
        path = None if cache is None else cache / f"scene_{first_seed + scene}_{resolution}{suffix}.npz"
        if path is not None and path.exists():
            with np.load(path) as stored:
                clouds = list(stored["points"])
            records = json.loads(path.with_suffix(".json").read_text())
        else:
            scans = simulate_scene(workpiece="random", seed=first_seed + scene, resolution=resolution,
                                   scans_per_scene=SIM_SCANS_PER_SCENE, views_per_fill=2, randomize=True,
                                   factors=factors, num_parts=num_parts)
            clouds = [scan.points for scan in scans]
            records = [{"bin_truth": scan.meta["bin_truth"], "factors": scan.meta.get("factors", {})} for scan in scans]
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(path, points=np.stack(clouds))
                path.with_suffix(".json").write_text(json.dumps(records, default=float))
        for index, (points, record) in enumerate(zip(clouds, records)):
            if count == num:
                return
            count += 1
            yield f"sim {first_seed + scene}.{index}", points, read_bin_truth(record), record["factors"]


def segment_timing(repeats: int, resolution: int = 548, reference=None) -> None:
    """What localizing adds to Segmenter.segment: whole segment() calls with --localize and with the same
    roi given (--roi: the same grid and network work, no detection; an uncropped randomized scan fits no
    frame whole), alternating, median of `repeats` each, on one randomized simulated scan of
    resolution^2 points (548 x 548: 300k), the shipped model; and detect_bin alone on the same scan."""
    from binseg.segment import Segmenter
    from binseg.simulation import simulate_scene

    points = simulate_scene(workpiece="random", seed=SIM_SEED, resolution=resolution, scans_per_scene=1,
                            randomize=True)[0].points
    plain = Segmenter.load(None, roi=detect_bin(points).roi)
    localized = Segmenter.load(None, localize=True, track_bin=False)
    tracked = Segmenter.load(None, localize=True)  # the default: the bin of the first scan, checked in each
    for segmenter in (plain, localized, tracked):
        segmenter.segment(points)
    times = {"plain": [], "localize": [], "tracked": [], "detect_bin": [], "reference": []}
    for _ in range(repeats):
        for name, segmenter in (("plain", plain), ("localize", localized), ("tracked", tracked)):
            start = time.perf_counter()
            segmenter.segment(points)
            times[name].append((time.perf_counter() - start) * 1e3)
        start = time.perf_counter()
        detect_bin(points)
        times["detect_bin"].append((time.perf_counter() - start) * 1e3)
        if reference is not None:
            start = time.perf_counter()
            reference(points)
            times["reference"].append((time.perf_counter() - start) * 1e3)
    median = {k: float(np.median(v)) if v else float("nan") for k, v in times.items()}
    finite = int(np.isfinite(points).all(axis=-1).sum())
    print(f"Segmenter.segment on a {resolution} x {resolution} randomized scan ({finite:,d} points), median of "
          f"{repeats}: --roi {median['plain']:.1f} ms, --localize --no-track {median['localize']:.1f} ms (adds "
          f"{median['localize'] - median['plain']:.1f} ms), --localize with the bin tracked (default) "
          f"{median['tracked']:.1f} ms (adds {median['tracked'] - median['plain']:.1f} ms); detect_bin alone "
          f"{median['detect_bin']:.1f} ms"
          + (f" (reference {median['reference']:.1f} ms, {median['reference'] / median['detect_bin']:.2f}x)"
             if reference is not None else ""))


def load_reference(path: Path):
    """detect_bin of another version of binseg/localization/bin.py (a file), loaded as its own module."""
    spec = importlib.util.spec_from_file_location("_reference_bin", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file runs
    spec.loader.exec_module(module)
    return module.detect_bin


def timing(repeats: int, reference=None) -> None:
    rng = np.random.default_rng(0)
    base = make_tote_scene(ToteScene(spacing=0.002, num_parts=10, seed=1))
    detectors = {"detect_bin": detect_bin} if reference is None else {"detect_bin": detect_bin, "reference": reference}
    for num in (300_000, 3_000_000):
        points = _resample(base, num, rng)
        times = {name: [] for name in detectors}
        for detector in detectors.values():
            detector(points)
        for _ in range(repeats):
            for name, detector in detectors.items():   # alternating: both see the same load
                start = time.perf_counter()
                detection = detector(points)
                times[name].append((time.perf_counter() - start) * 1e3)
                if name == "detect_bin":
                    stages = detection.diagnostics["timings_ms"]
        line = (f"{num:>9,d} points: detect_bin median {np.median(times['detect_bin']):.1f} ms "
                f"(min {min(times['detect_bin']):.1f}); stages {stages}")
        if reference is not None:
            ratio = np.median(times["reference"]) / np.median(times["detect_bin"])
            line += (f"; reference median {np.median(times['reference']):.1f} ms (min {min(times['reference']):.1f}),"
                     f" {ratio:.2f}x faster now")
        print(line)


def real_pictures(folder: Path, phoxi: Path = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "phoxi") -> None:
    """detection_picture of each shared real PhoXi scan, and the share of its labelled parts inside."""
    from binseg.io.layout import read_phoxi_scans
    from binseg.localization.overlay import detection_picture
    from binseg.pictures import write_png

    folder.mkdir(parents=True, exist_ok=True)
    for index, scan in enumerate(read_phoxi_scans(phoxi)):
        detection = detect_bin(scan.points)
        inside = detection.interior_mask(scan.points, tolerance=0.01)[scan.labels == 1].mean()
        write_png(folder / f"localization_phoxi_{index}.png", detection_picture(scan.points, detection))
        print(f"phoxi {index}: {detection.kind}, floor tilted {detection.diagnostics['floor_tilt_deg']:.2f} deg, "
              f"{inside:.1%} of the labelled part points inside -> {folder / f'localization_phoxi_{index}.png'}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--sim", type=int, default=0, help="randomized simulated scans to judge")
    parser.add_argument("--sim-cache", type=Path, default=None)
    parser.add_argument("--sim-resolution", type=int, default=SIM_RESOLUTION)
    parser.add_argument("--sim-seed", type=int, default=SIM_SEED,
                        help="first scene seed (the benchmark set is SIM_SEED; develop on others)")
    parser.add_argument("--close-view", action="store_true",
                        help="simulate the scans with the randomizer's close_view factor: the bin fills the view and "
                             "its rim leaves it, as in a close-up cell")
    parser.add_argument("--sim-parts", type=int, default=None, metavar="N",
                        help="parts in each simulated bin when full (default: drawn per scene; 130 heaps most bins to "
                             "the rim)")
    parser.add_argument("--frame-tilt", type=float, default=0.0, metavar="DEG",
                        help="judge the simulated scans in a world frame this far off level (each scan about its own "
                             "horizontal axis; see binseg.localization.scenes.tilted_frame)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--no-timing", action="store_true")
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--reference", type=Path, default=None, metavar="BIN_PY",
                        help="another version of binseg/localization/bin.py, timed and judged beside the current one")
    parser.add_argument("--real-pictures", type=Path, default=None, metavar="DIR",
                        help="also write DIR/localization_phoxi_<i>.png for the shared real PhoXi scans (the docs' "
                             "pictures; a dev set, nothing is fitted to them)")
    args = parser.parse_args()
    if args.real_pictures is not None:
        real_pictures(args.real_pictures)
    reference = None if args.reference is None else load_reference(args.reference)
    if not args.no_timing:
        timing(args.repeats, reference)
        segment_timing(args.repeats, reference=reference)
    passed, reference_passed = 0, 0
    for seed in range(args.scenes):
        scene = random_tote_scene(seed)
        points = make_tote_scene(scene)
        detection = detect_bin(points)
        ok, angle, height, outline = judge(detection, bin_truth(scene))
        passed += ok
        line = (f"scene {seed:3d}: {detection.kind:12s} floor {angle:.2f} deg {height * 1e3:5.1f} mm, "
                f"outline {outline * 1e3:6.1f} mm {'ok' if ok else 'FAIL'}")
        if reference is not None:
            before = judge(reference(points), bin_truth(scene))
            reference_passed += before[0]
            line += f"  (reference: outline {before[3] * 1e3:6.1f} mm {'ok' if before[0] else 'FAIL'})"
        print(line)
    if args.scenes:
        print(f"procedural: {passed} of {args.scenes} scenes within 1 deg / 5 mm / 1 cm ({passed / args.scenes:.0%})"
              + (f"; reference {reference_passed} of {args.scenes}" if reference is not None else ""))
    if args.sim:
        passed, passed_strict, times, reasons, by_confidence = 0, 0, [], {}, []
        reference_passed, reference_times = 0, []
        for number, (name, points, truth, factors) in enumerate(
                simulated_scans(args.sim, args.sim_cache, args.sim_resolution, args.sim_seed,
                                {"close_view": True} if args.close_view else None, args.sim_parts)):
            if args.frame_tilt:
                points, truth = tilted_frame(points, truth, args.frame_tilt, seed=args.sim_seed * 1000 + number)
            start = time.perf_counter()
            detection = detect_bin(points)
            times.append((time.perf_counter() - start) * 1e3)
            ok, angle, height, outline = judge(detection, truth, points)
            if reference is not None:
                start = time.perf_counter()
                old = reference(points)
                reference_times.append((time.perf_counter() - start) * 1e3)
                before = judge(old, truth, points)
                reference_passed += before[0]
            strict = judge(detection, truth)
            passed += ok
            passed_strict += strict[0]
            reason = "ok" if ok else ("kind" if detection.kind != truth["kind"] else
                                      "floor" if angle >= 1 or height >= 0.005 else "outline")
            far_off = detection.kind != truth["kind"] or height >= FAR_FLOOR or outline >= FAR_OUTLINE
            by_confidence.append((detection.confidence >= CONFIDENT, ok, far_off))
            reasons[reason] = reasons.get(reason, 0) + 1
            line = (f"{name}: {truth['kind'][:4]}->{detection.kind:12s} floor {angle:.2f} deg {height * 1e3:5.1f} mm, "
                    f"outline {outline * 1e3:6.1f} mm (whole rim {strict[3] * 1e3:6.1f} mm) "
                    f"{'ok' if ok else 'FAIL: ' + reason}  {times[-1]:.0f} ms")
            if reference is not None:
                line += f"  (reference: outline {before[3] * 1e3:6.1f} mm {'ok' if before[0] else 'FAIL'})"
            if args.verbose:
                line += "  " + " ".join(f"{k}={factors[k]}" for k in ("bin_style", "sensor", "support", "tilt_deg")
                                         if k in factors)
            print(line)
        print(f"simulated: {passed} of {len(times)} scans within 1 deg / 5 mm / 1 cm on the rim the scan sees "
              f"({passed / len(times):.0%}; {passed_strict} on the whole rim), failures by first failing "
              f"criterion {reasons}, detect_bin median {np.median(times):.1f} ms per {args.sim_resolution} x "
              f"{args.sim_resolution} scan"
              + (f"; reference {reference_passed} of {len(times)}, median {np.median(reference_times):.1f} ms"
                 if reference is not None else ""))
        for confident in (True, False):
            rows = [(ok, far) for sure, ok, far in by_confidence if sure == confident]
            if rows:
                print(f"confidence {'>=' if confident else '<'} {CONFIDENT}: {len(rows)} scans, "
                      f"{sum(ok for ok, _ in rows)} within the thresholds, {sum(far for _, far in rows)} far off "
                      f"(wrong kind, floor >= {FAR_FLOOR * 1e3:.0f} mm or outline >= {FAR_OUTLINE * 1e2:.0f} cm)")


if __name__ == "__main__":
    main()
