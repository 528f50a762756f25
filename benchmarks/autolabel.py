"""Auto-labelling: speed of equation 2, and label quality on simulated scans (the defaults come from here).

Speed: a 300k-point filled scan against a 1M-point merged reference (KD-tree build once per bin, query per
scan), as a ratio to a sort-by-cell numpy scheme that checks every (point, reference point) pair of a cell.
Quality: simulated bins (binseg.simulation, PhoXi noise model) scanned empty several times and filled at
four fill levels; per-point mean IoU (background and workpiece) of the labels against the simulator's truth,
of the point labels (equation 2, then the isolated-point filter) and after the labelled depth map with
closing and opening ("map"), over a sweep of the empty-bin smoothing, s_gc, d_max, neighbouring cells, the
isolated-point filter and the opening kernel.

    .venv/bin/python benchmarks/autolabel.py                 # both parts (a few minutes on 2 cores)
    .venv/bin/python benchmarks/autolabel.py --part speed
    .venv/bin/python benchmarks/autolabel.py --part screenshots --out docs/img   # the editor on a simulated bin
    .venv/bin/python benchmarks/autolabel.py --part quality --noise phoxi --smoothings 0 \\
        --cell-sizes 2 3 5 --d-maxes 1 1.5 2 2.5 --neighbours false true --openings 1 --min-neighbours 0
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from binseg.autolabel import build_reference, label_by_difference, remove_isolated
from binseg.autolabel.closing import label_depth_map
from binseg.autolabel.config import AutolabelConfig
from binseg.autolabel.dataset import label_agreement
from binseg.config import PreprocessConfig


def _seconds(function, repeats=3):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), result


def _pairs_by_cell(filled, empty, cell_size, d_max, chunk=50_000):
    """The alternative: sort the reference by cell and test every pair of a cell, in chunks."""
    origin = empty[:, :2].min(axis=0)
    def cell(points):
        ij = np.floor((points[:, :2] - origin) / cell_size + 0.5).astype(np.int64) + 1
        return ij[:, 1] * (cols + 2) + ij[:, 0]
    cols = int(np.ceil((empty[:, 0].max() - origin[0]) / cell_size)) + 2
    rows = int(np.ceil((empty[:, 1].max() - origin[1]) / cell_size)) + 2
    ref_cell = cell(empty)
    order = np.argsort(ref_cell, kind="stable")
    sorted_ref, counts = empty[order], np.bincount(ref_cell, minlength=(rows + 2) * (cols + 2))
    starts = np.cumsum(counts) - counts
    query_cell = np.clip(cell(filled), 0, len(counts) - 1)
    background = np.zeros(len(filled), dtype=bool)
    for begin in range(0, len(filled), chunk):
        block, block_cell = filled[begin:begin + chunk], query_cell[begin:begin + chunk]
        per_point = counts[block_cell]
        query = np.repeat(np.arange(len(block)), per_point)
        offset = np.arange(per_point.sum()) - np.repeat(np.cumsum(per_point) - per_point, per_point)
        ref = np.repeat(starts[block_cell], per_point) + offset
        close = ((sorted_ref[ref] - block[query]) ** 2).sum(axis=1) <= d_max ** 2
        background[begin + query[close]] = True
    return background


def speed() -> None:
    rng = np.random.default_rng(0)
    config = AutolabelConfig()
    # A 600 x 400 mm bin floor with 0.5 mm noise; 30 % of the filled points lie on parts 2 cm higher.
    def floor(count):
        return np.c_[rng.uniform(-0.3, 0.3, count), rng.uniform(-0.2, 0.2, count), rng.normal(0, 5e-4, count)]
    empty = floor(1_000_000).astype(np.float32)
    filled = floor(300_000).astype(np.float32)
    filled[rng.random(len(filled)) < 0.3, 2] += 0.02
    build_s, reference = _seconds(lambda: build_reference([empty], cell_size=config.cell_size))
    query_s, labels = _seconds(lambda: label_by_difference(filled, reference, d_max=config.d_max))
    query_1_s, _ = _seconds(lambda: label_by_difference(filled, reference, d_max=config.d_max, workers=1))
    neighbours_s, _ = _seconds(lambda: label_by_difference(filled, reference, d_max=config.d_max,
                                                           check_neighbours=True))
    pairs_s, pairs = _seconds(lambda: _pairs_by_cell(filled.astype(np.float64), empty.astype(np.float64),
                                                     config.cell_size, config.d_max), repeats=1)
    print(f"300k-point scan vs 1M-point reference, s_gc {config.cell_size * 1e3:g} mm, d_max {config.d_max * 1e3:g} mm")
    print(f"  build reference (once per bin)   {build_s * 1e3:8.0f} ms")
    print(f"  label one scan, own cell         {query_s * 1e3:8.0f} ms  ({query_1_s * 1e3:.0f} ms on one thread)")
    print(f"  label one scan, + 8 neighbours   {neighbours_s * 1e3:8.0f} ms")
    print(f"  build + label (first scan)       {(build_s + query_s) * 1e3:8.0f} ms")
    print(f"  sort-by-cell pair scheme          {pairs_s * 1e3:8.0f} ms per scan: KD-tree query "
          f"{pairs_s / query_s:.1f}x faster; same labels: {bool(((labels == 0) == pairs).all())}")


def _simulate(num_scenes: int, num_empty: int, resolution: int, workpieces: list[str], bin_name: str, noise: str):
    from binseg.simulation import simulate_empty_scan, simulate_scene

    empties = [simulate_empty_scan(bin=bin_name, seed=1000 + k, resolution=resolution, noise=noise).points.reshape(-1, 3)
               for k in range(num_empty)]
    filled = []
    for scene in range(num_scenes):
        workpiece = workpieces[scene % len(workpieces)]
        for scan in simulate_scene(bin=bin_name, workpiece=workpiece, seed=scene, resolution=resolution, noise=noise):
            filled.append((workpiece, scan.points.reshape(-1, 3), scan.labels.reshape(-1)))
    return empties, filled


def quality(args) -> None:
    preprocess = PreprocessConfig()
    defaults = AutolabelConfig()
    for noise in args.noise:
        start = time.perf_counter()
        empties, filled = _simulate(args.scenes, args.empty_scans, args.resolution, args.workpieces, args.bin, noise)
        print(f"\nsimulated {len(empties)} empty and {len(filled)} filled scans of '{args.bin}' "
              f"({', '.join(args.workpieces)}; {args.resolution}^2 pixels, {noise} noise) in "
              f"{time.perf_counter() - start:.0f} s; closing kernel {defaults.closing_kernel}")
        rows = []
        for smoothing_mm, cell_mm in itertools.product(args.smoothings, args.cell_sizes):
            reference = build_reference(empties, cell_size=cell_mm / 1000, smoothing=smoothing_mm / 1000)
            for d_mm, neighbours in itertools.product(args.d_maxes, args.neighbours):
                results = {(isolated, opening): ([], []) for isolated in args.min_neighbours for opening in args.openings}
                for _, points, truth in filled:
                    difference = label_by_difference(points, reference, d_max=d_mm / 1000, check_neighbours=neighbours)
                    for (isolated, opening), (before, after) in results.items():
                        labels = remove_isolated(points, difference, radius=defaults.isolated_radius,
                                                 min_neighbours=isolated)
                        mapped = label_depth_map(points, labels, pixel_size=preprocess.pixel_size,
                                                 pixel_size_rule=preprocess.pixel_size_rule,
                                                 frame_size=preprocess.frame_size, fill_kernel=preprocess.fill_kernel,
                                                 closing_kernel=defaults.closing_kernel,
                                                 opening_kernel=opening).point_labels
                        before.append(label_agreement(labels, truth)["mean_iou"])
                        after.append(label_agreement(mapped, truth)["mean_iou"])
                for (isolated, opening), (before, after) in results.items():
                    rows.append((smoothing_mm, cell_mm, d_mm, neighbours, isolated, opening, float(np.mean(before)),
                                 float(np.mean(after)), float(np.min(after))))
        print(f"| smoothing mm | s_gc mm | d_max mm | neighbours | min neighbours | opening | mIoU points | "
              f"mIoU map | worst scan |\n|---|---|---|---|---|---|---|---|---|")
        for smoothing_mm, cell_mm, d_mm, neighbours, isolated, opening, before, after, worst in rows:
            print(f"| {smoothing_mm:g} | {cell_mm:g} | {d_mm:g} | {neighbours} | {isolated} | {opening} | {before:.2%} | "
                  f"{after:.2%} | {worst:.2%} |")
        best = max(rows, key=lambda row: row[7])
        print(f"best ({noise}): smoothing {best[0]:g} mm, s_gc {best[1]:g} mm, d_max {best[2]:g} mm, neighbours "
              f"{best[3]}, min neighbours {best[4]}, opening {best[5]}: {best[6]:.2%} on points -> {best[7]:.2%} "
              "mean IoU after the map step")
    print(f"defaults (AutolabelConfig): smoothing {defaults.smoothing * 1e3:g} mm, s_gc {defaults.cell_size * 1e3:g} mm, "
          f"d_max {defaults.d_max * 1e3:g} mm, neighbours {defaults.check_neighbours}, isolated: fewer than "
          f"{defaults.min_neighbours} within {defaults.isolated_radius * 1e3:g} mm, closing {defaults.closing_kernel}, "
          f"opening {defaults.opening_kernel}")


def screenshots(args) -> None:
    """The label editor on an automatically labelled simulated bin (docs/img/editor_sim_*.png)."""
    import tempfile
    from pathlib import Path

    from playwright.sync_api import sync_playwright

    from binseg.cli import main as binseg_main
    from binseg.relabel.app import EditorServer
    from binseg.simulation import simulate_empty_scan, simulate_scene

    work = Path(tempfile.mkdtemp(prefix="binseg-editor-"))
    empties, filled = [], []
    for k in range(args.empty_scans):
        empties.append(work / f"empty_{k}.npy")
        np.save(empties[-1], simulate_empty_scan(bin=args.bin, seed=1000 + k, resolution=args.resolution).points)
    for index, scan in enumerate(simulate_scene(bin=args.bin, workpiece=args.workpieces[0], seed=0,
                                                resolution=args.resolution)):
        filled.append(work / f"filled_{index}.npy")
        np.save(filled[-1], scan.points)
    binseg_main(["autolabel", "--empty", *map(str, empties), "--filled", *map(str, filled), "--out", str(work / "auto")])
    launch = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with EditorServer(work / "auto", port=0) as server, sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=launch)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(server.url + "#000001")
        page.wait_for_function("document.getElementById('status').textContent === 'loaded'", timeout=30000)
        page.screenshot(path=str(out / "editor_sim_overview.png"))
        for _ in range(3):
            page.keyboard.press("+")
        page.screenshot(path=str(out / "editor_sim_zoomed.png"))
        browser.close()
    print(f"screenshots in {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("speed", "quality", "both", "screenshots"), default="both")
    parser.add_argument("--out", default="docs/img", help="folder for --part screenshots")
    parser.add_argument("--scenes", type=int, default=3, help="simulated scenes (4 fill levels each)")
    parser.add_argument("--empty-scans", type=int, default=3, help="empty-bin scans merged into the reference")
    parser.add_argument("--resolution", type=int, default=512, help="simulated camera image side, pixels")
    parser.add_argument("--bin", default="euro_quarter")
    parser.add_argument("--workpieces", nargs="+", default=["plate_holes", "l_bracket", "flange"])
    parser.add_argument("--noise", nargs="+", default=["phoxi", "ideal"], help="simulator noise models")
    parser.add_argument("--smoothings", type=float, nargs="+", default=[0.0, 3.0],
                        help="cells of the empty-bin smoothing, mm (0 = none)")
    parser.add_argument("--cell-sizes", type=float, nargs="+", default=[3.0], help="s_gc values, mm")
    parser.add_argument("--d-maxes", type=float, nargs="+", default=[2.0, 2.5, 3.0], help="d_max values, mm")
    parser.add_argument("--openings", type=int, nargs="+", default=[1, 3], help="opening kernels (1 = none)")
    parser.add_argument("--min-neighbours", type=int, nargs="+", default=[0, 3],
                        help="isolated-point thresholds (0 = none)")
    parser.add_argument("--neighbours", type=lambda v: v.lower() in ("1", "true", "yes"), nargs="+",
                        default=[True], help="check the neighbouring cells (true/false; several to compare)")
    args = parser.parse_args()
    if args.part in ("speed", "both"):
        speed()
    if args.part in ("quality", "both"):
        quality(args)
    if args.part == "screenshots":
        screenshots(args)


if __name__ == "__main__":
    main()
