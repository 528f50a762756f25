"""Speed at the point counts of current sensors (#12): Segmenter.segment with the shipped model on synthetic
bin-like organized scans of 300k to 5M points, per stage, for the OLD projection path and the new one in the
same run (repeats interleaved, so that both see the same load), with the ratio old / new and the peak memory
of one call.

OLD is a copy (below) of the numpy code that binseg ran before #12: finite_rows, robust_extent and
fit_grid, cloud_to_depth (np.maximum.at) and mask_to_labels; it is patched into binseg.pipeline and
binseg.types for the old runs. NEW is whatever binseg runs now (the compiled kernels of
binseg.projection._kernels when numba is installed). Every old and new call must give the same labels.

    nice -n 10 .venv/bin/python benchmarks/scale.py [--counts 300000 1000000 3000000 5000000] [--repeats 9]
        [--fallback] [--candidates] [--one-thread]

--one-thread adds the new code on one thread (BINSEG_THREADS=1: the compiled kernels without splitting the
cloud over the cores) as a column, for the ratio of the threaded kernels; the CPU-clock table sums the
threads, so it shows their cost, not their speed. --candidates times the candidates for the winner of each cell (np.maximum.at, argsort + reduceat, lexsort,
torch's scatter_reduce) against the compiled kernel, at the largest count. --fallback adds the new code's numpy path (what runs without numba) as a third column. Peak memory is
tracemalloc's peak over one segment() call (numpy's allocations, not torch's own), above the input cloud.
Needs nothing outside the repository (the scene is binseg.synthetic's).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time
import tracemalloc

import numpy as np

import binseg.pipeline
import binseg.types
from binseg._checks import GridSizeError, InputError
from binseg.projection import _kernels
from binseg.projection.grid import (MAX_GRID_CELLS, _cells_needed, _check_scene_size, choose_pixel_size)
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, DepthMap, Grid

STAGES = ("project", "fill", "frame", "network", "back_map")


# --- the old projection path (binseg before #12; comments and the roi checks left out) ---------------

def _old_finite_rows(points):
    with np.errstate(invalid="ignore", over="ignore"):
        return np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])


def _old_robust_extent(xy):
    from scipy import ndimage

    xy = np.asarray(xy)[:, :2]
    sample = xy[:: max(1, len(xy) // 20000)].astype(np.float64)
    low, high = np.percentile(sample, [1, 99], axis=0)
    span = float((high - low).max())
    if not span > 0:
        span = max(float(np.abs(low).max()) * 1e-6, 1e-6)
    sides = high - low
    spacing = float(np.sqrt(max(sides[0], span * 1e-3) * max(sides[1], span * 1e-3) / len(xy)))
    cell = max(span / 64, 4 * spacing)
    num_cells = int(np.ceil(3 * span / cell)) + 1
    x, y = xy[:, 0], xy[:, 1]
    scale = np.asarray(1 / cell, xy.dtype)
    col = np.floor((x - np.asarray(low[0] - span, xy.dtype)) * scale)
    row = np.floor((y - np.asarray(low[1] - span, xy.dtype)) * scale)
    inside = (col >= 0) & (col < num_cells) & (row >= 0) & (row < num_cells)
    all_inside = bool(inside.all())
    if not all_inside:
        x, y, col, row = x[inside], y[inside], col[inside], row[inside]
    flat = row.astype(np.int64) * num_cells + col.astype(np.int64)
    counts = np.bincount(flat, minlength=num_cells * num_cells)
    groups, num_groups = ndimage.label(counts.reshape(num_cells, num_cells) > 0, structure=np.ones((3, 3), bool))
    groups = groups.ravel()
    points_per_group = np.bincount(groups, weights=counts, minlength=num_groups + 1)
    is_scene_group = points_per_group >= 0.01 * len(xy)
    is_scene_group[0] = False
    if not is_scene_group.any():
        is_scene_group[np.argmax(points_per_group[1:]) + 1] = True
    if not is_scene_group[1:].all():
        keep = is_scene_group[groups[flat]]
        x, y = x[keep], y[keep]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def _old_fit_grid(points, *, pixel_size=0.001, frame_size=800, rule="paper", roi=None):
    if roi is None:
        points = np.asarray(points)
        is_finite = _old_finite_rows(points)
        if not is_finite.any():
            raise InputError("points must contain at least one finite point, got none")
        x_min, x_max, y_min, y_max = _old_robust_extent(points if is_finite.all() else points[is_finite])
        source = "cloud"
    else:
        x_min, x_max, y_min, y_max = (float(v) for v in roi)
        source = "roi"
    _check_scene_size(x_max - x_min, y_max - y_min, source)
    size = choose_pixel_size((x_max - x_min, y_max - y_min), pixel_size=pixel_size, frame_size=frame_size, rule=rule)
    shape = (_cells_needed(y_max - y_min, size), _cells_needed(x_max - x_min, size))
    if shape[0] * shape[1] > MAX_GRID_CELLS:
        raise GridSizeError("too many cells")
    return Grid(origin_xy=(x_min, y_min), pixel_size=size, shape=shape)


def _old_cloud_to_depth(points, grid):
    points = np.asarray(points)
    cell = grid.cells_of(points)
    if cell.min(initial=0) >= 0:
        inside, inside_cell, z = np.arange(len(cell)), cell, points[:, 2].astype(np.float32, copy=False)
    else:
        inside = np.flatnonzero(cell >= 0)
        inside_cell = cell[inside]
        z = points[inside, 2].astype(np.float32)
    top = np.full(grid.num_cells, -np.inf, dtype=np.float32)
    np.maximum.at(top, inside_cell, z)
    is_top = z == top[inside_cell]
    winner = np.full(grid.num_cells, -1, dtype=np.int64)
    np.maximum.at(winner, inside_cell[is_top], inside[is_top])
    depth = np.where(winner >= 0, top, np.nan).astype(np.float32)
    return DepthMap(depth=depth.reshape(grid.shape), grid=grid, winner=winner.reshape(grid.shape),
                    point_cell=cell)


def _old_mask_to_labels(mask, depth_map, *, outside_label=BACKGROUND):
    cell_labels, point_cell = np.asarray(mask).astype(np.uint8).ravel(), depth_map.point_cell
    labels = np.full(len(point_cell), outside_label, dtype=np.uint8)
    projected = point_cell >= 0
    labels[projected] = cell_labels[point_cell[projected]]
    return labels


@contextlib.contextmanager
def patched(module, **replacements):
    saved = {name: getattr(module, name) for name in replacements}
    for name, value in replacements.items():
        setattr(module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


def _old_fit_grid_call(points, *, finite=None, **options):
    return _old_fit_grid(points, **options)  # the old fit_grid had no finite= (it always computed its own)


@contextlib.contextmanager
def old_path():
    """The old code: PointCloud.is_valid computed on every call, as the old finite_rows."""
    with patched(binseg.pipeline, fit_grid=_old_fit_grid_call, cloud_to_depth=_old_cloud_to_depth,
                 mask_to_labels=_old_mask_to_labels), \
            patched(binseg.types.PointCloud, is_valid=property(lambda cloud: _old_finite_rows(cloud.points))):
        yield


@contextlib.contextmanager
def numpy_fallback():
    """The new code without the compiled kernels (as where numba is not installed)."""
    saved = _kernels.get()
    _kernels._STATE["kernels"] = None
    try:
        yield
    finally:
        _kernels._STATE["kernels"] = saved


@contextlib.contextmanager
def one_thread():
    """The new code with its kernels on one thread (what ran before they were split over the cores)."""
    saved = os.environ.get("BINSEG_THREADS")
    os.environ["BINSEG_THREADS"] = "1"
    try:
        yield
    finally:
        if saved is None:
            del os.environ["BINSEG_THREADS"]
        else:
            os.environ["BINSEG_THREADS"] = saved


# --- candidates for the winner of each cell --------------------------------------------------------------

def _winner_candidates():
    """cloud_to_depth's winner step, (cells, heights, indices of the projected points) -> (top, winner),
    each exact (highest point, ties to the larger index)."""

    def maximum_at(cell, z, index, num_cells):  # the old code
        top = np.full(num_cells, -np.inf, np.float32)
        np.maximum.at(top, cell, z)
        is_top = z == top[cell]
        winner = np.full(num_cells, -1, np.int64)
        np.maximum.at(winner, cell[is_top], index[is_top])
        return top, winner

    def argsort_reduceat(cell, z, index, num_cells):
        order = np.argsort(cell, kind="stable")  # within a cell, index order
        cells, heights, indices = cell[order], z[order], index[order]
        starts = np.flatnonzero(np.r_[True, cells[1:] != cells[:-1]])
        group_top = np.maximum.reduceat(heights, starts)
        sizes = np.diff(np.r_[starts, len(cells)])
        reaches = heights == np.repeat(group_top, sizes)
        group_winner = np.maximum.reduceat(np.where(reaches, indices, -1), starts)
        top = np.full(num_cells, -np.inf, np.float32)
        winner = np.full(num_cells, -1, np.int64)
        top[cells[starts]], winner[cells[starts]] = group_top, group_winner
        return top, winner

    def lexsort(cell, z, index, num_cells):
        order = np.lexsort((index, z, cell))  # by cell, then height, then index: a cell's last point wins
        cells = cell[order]
        last = np.flatnonzero(np.r_[cells[1:] != cells[:-1], True])
        top = np.full(num_cells, -np.inf, np.float32)
        winner = np.full(num_cells, -1, np.int64)
        top[cells[last]], winner[cells[last]] = z[order][last], index[order][last]
        return top, winner

    def torch_scatter_reduce(cell, z, index, num_cells):
        import torch

        cell_t, z_t, index_t = torch.from_numpy(cell), torch.from_numpy(z), torch.from_numpy(index)
        top = torch.full((num_cells,), -np.inf).scatter_reduce_(0, cell_t, z_t, "amax")
        is_top = z_t == top[cell_t]
        winner = torch.full((num_cells,), -1, dtype=torch.int64).scatter_reduce_(
            0, cell_t[is_top], index_t[is_top], "amax")
        return top.numpy(), winner.numpy()

    return {"np.maximum.at (old)": maximum_at, "argsort + np.maximum.reduceat": argsort_reduceat,
            "np.lexsort (cell, z, index)": lexsort, "torch scatter_reduce amax": torch_scatter_reduce}


def compare_candidates(points: np.ndarray, grid: Grid, repeats: int) -> None:
    """cloud_to_depth's cost split into the cell of every point (numpy, float64, as Grid.cells_of) and the
    winner step for each candidate; against the compiled kernel, which does both in one pass."""
    from binseg.projection import cloud_to_depth
    from binseg.types import finite_rows

    def median_ms(function):
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = function()
            times.append((time.perf_counter() - start) * 1e3)
        return float(np.median(times)), result

    def cells():
        cell = grid.cells_of(points)
        cell[~finite_rows(points)] = -1
        inside = np.flatnonzero(cell >= 0)
        return cell[inside], points[inside, 2].astype(np.float32), inside

    cells_ms, (cell, z, index) = median_ms(cells)
    reference = cloud_to_depth(points, grid)
    print(f"\ncandidates for the winner of each cell, {len(points):,} points, {grid.num_cells:,} cells "
          f"(median of {repeats}):\n")
    print("| candidate | cell of every point (ms) | winner per cell (ms) | total (ms) |")
    print("| --- | ---: | ---: | ---: |")
    for name, candidate in _winner_candidates().items():
        winner_ms, (top, winner) = median_ms(lambda: candidate(cell, z, index, grid.num_cells))
        if not np.array_equal(winner.reshape(grid.shape), reference.winner):
            raise AssertionError(f"{name} picks other winners")
        print(f"| {name} | {cells_ms:.1f} | {winner_ms:.1f} | {cells_ms + winner_ms:.1f} |")
    kernel_ms, _ = median_ms(lambda: cloud_to_depth(points, grid))
    print(f"| compiled kernel (numba), both in one pass | | | {kernel_ms:.1f} |")


# --- the scene --------------------------------------------------------------------------------------------

def bin_cloud(num_points: int, seed: int = 0) -> np.ndarray:
    """An organized (H, W, 3) float32 top-down scan of a 0.6 x 0.4 m bin with 30 plates, about num_points
    points: heights with 0.5 mm noise, 10 % of the points missing (NaN) and 0.05 % flying pixels 0.3-1.5 m
    off the bin (stray points: outside the grid)."""
    spacing = float(np.sqrt(0.6 * 0.4 / num_points))
    scene = make_toy_scene(bin_size=(0.6, 0.4), spacing=spacing, jitter=0.5, dropout=0.0, num_parts=30,
                           noise_std=0.0005, seed=seed)
    num_x, num_y = int(0.6 / spacing) + 1, int(0.4 / spacing) + 1  # make_toy_scene's meshgrid, in its order
    points = scene.points.copy().reshape(num_y, num_x, 3)
    flat = points.reshape(-1, 3)
    rng = np.random.default_rng(seed)
    flying = rng.choice(len(flat), len(flat) // 2000, replace=False)
    offset = rng.uniform(0.3, 1.5, (len(flying), 2)) * rng.choice([-1, 1], (len(flying), 2))
    flat[flying, :2] += offset.astype(np.float32)
    flat[rng.random(len(flat)) < 0.1] = np.nan
    return points


# --- timing -----------------------------------------------------------------------------------------------

class _ProcessClock:
    """Stands in for the time module in binseg.pipeline and binseg.segment: their stage timings become
    CPU time of this process, which leaves out the time the scheduler gives to other processes."""

    perf_counter = staticmethod(time.process_time)


@contextlib.contextmanager
def _cpu_clock():
    import binseg.segment

    with patched(binseg.pipeline, time=_ProcessClock), patched(binseg.segment, time=_ProcessClock):
        yield


def run(segmenter, points, variant):
    context = {"old": old_path, "new": contextlib.nullcontext, "fallback": numpy_fallback,
               "one_thread": one_thread}[variant]
    with context():
        return segmenter.segment(points)


def peak_memory_mb(segmenter, points, variant) -> float:
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        run(segmenter, points, variant)
        return tracemalloc.get_traced_memory()[1] / 2 ** 20
    finally:
        tracemalloc.stop()


def measure(segmenter, points, variants, repeats):
    """{clock: {variant: median ms per stage}}, {variant: peak MB}; repeats interleaved across variants."""
    reference = None
    for variant in variants:  # warm-up, and every variant must give the same labels
        labels = run(segmenter, points, variant).labels
        if reference is None:
            reference = labels
        elif not np.array_equal(labels, reference):
            raise AssertionError(f"{variant} labels differ from {variants[0]}'s")
    medians = {}
    for clock, context in (("wall", contextlib.nullcontext), ("cpu", _cpu_clock)):
        rows = {variant: [] for variant in variants}
        with context():
            for _ in range(repeats):
                for variant in variants:
                    timings = run(segmenter, points, variant).timings_ms
                    timings["around"] = sum(timings[stage] for stage in ("project", "fill", "frame", "back_map"))
                    rows[variant].append(timings)
        medians[clock] = {variant: {key: float(np.median([row[key] for row in rows[variant]]))
                                    for key in rows[variant][0]} for variant in variants}
    memory = {variant: peak_memory_mb(segmenter, points, variant) for variant in variants}
    return medians, memory


def cell(old: float, new: float) -> str:
    return f"{old:.1f} → {new:.1f} ({old / new:.1f}x)"


def print_table(results, clock: str) -> None:
    print("| points | project | fill | frame | network | back-map | around the network | whole pipeline "
          "| peak memory (MB) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for num_points, (shape, grid, medians, memory) in results.items():
        old, new = medians[clock]["old"], medians[clock]["new"]
        columns = [cell(old[key], new[key]) for key in STAGES + ("around", "segment_total")]
        columns.append(f"{memory['old']:.0f} → {memory['new']:.0f}")
        print(f"| {shape[0] * shape[1]:,} | " + " | ".join(columns) + " |")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--counts", type=int, nargs="+", default=[300_000, 1_000_000, 3_000_000, 5_000_000])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--fallback", action="store_true", help="also time the new code's numpy path")
    parser.add_argument("--one-thread", action="store_true",
                        help="also time the new code with its kernels on one thread (BINSEG_THREADS=1)")
    parser.add_argument("--candidates", action="store_true",
                        help="also time the candidates for the winner of each cell at the largest count")
    parser.add_argument("--model", default=None, help="checkpoint (default: the shipped model); a model whose "
                        "input is the height above the bin floor locates the bin in every scan, --localize or not")
    parser.add_argument("--localize", action="store_true",
                        help="include bin localization (the shipped model recommends it; its own cost is measured "
                             "by benchmarks/localization.py and benchmarks/segment.py)")
    args = parser.parse_args()

    from binseg.segment import Segmenter

    start = time.perf_counter()
    compiled = _kernels.warm_up()
    warm_ms = (time.perf_counter() - start) * 1e3
    segmenter = Segmenter.load(args.model, localize=args.localize)  # the stages of #12: projection to back-map
    config = segmenter.preprocess_config
    variants = ("old", "new") + (("fallback",) if args.fallback else ()) + (("one_thread",) if args.one_thread else ())
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} at start; new path {'compiled (numba)' if compiled else 'numpy (no numba)'}, "
          f"kernels loaded in {warm_ms:.0f} ms, split over {_kernels.num_parts(10 ** 9)} threads; model {segmenter.info.get('path')}, "
          f"input {config.height_input}, localize {segmenter.localize}, torch, frame {config.frame_size}, pixel size rule "
          f"{config.pixel_size_rule} from {config.pixel_size * 1e3:g} mm; median of {args.repeats} calls per clock")
    results = {}
    for num_points in args.counts:
        points = bin_cloud(num_points)
        medians, memory = measure(segmenter, points, variants, args.repeats)
        grid = segmenter.segment(points).prepared.depth_map.grid
        results[num_points] = (points.shape, grid, medians, memory)
        old, new = medians["wall"]["old"], medians["wall"]["new"]
        print(f"{points.shape[0] * points.shape[1]:,} points ({points.shape[0]}x{points.shape[1]}), grid "
              f"{grid.shape[0]}x{grid.shape[1]} at {grid.pixel_size * 1e3:g} mm: whole {old['segment_total']:.1f}"
              f" -> {new['segment_total']:.1f} ms, around the network {new['around']:.1f} ms", flush=True)

    print(f"\nload average at end {os.getloadavg()[0]:.1f}\n\nwall-clock ms, old → new (old / new):\n")
    print_table(results, "wall")
    print("\nCPU ms of this process (time.process_time: leaves out the time other processes had the core), "
          "old → new (old / new):\n")
    print_table(results, "cpu")
    if args.candidates:
        points = bin_cloud(max(args.counts)).reshape(-1, 3)
        compare_candidates(points, segmenter.segment(points).prepared.depth_map.grid, args.repeats)
    if args.one_thread:
        print("\nthe kernels on one thread → split over the cores (one / split), wall ms: project, back-map, "
              "around the network, whole")
        for num_points, (shape, grid, medians, memory) in results.items():
            one, new = medians["wall"]["one_thread"], medians["wall"]["new"]
            print(f"  {shape[0] * shape[1]:>9,}: " + "; ".join(cell(one[key], new[key]) for key in
                                                            ("project", "back_map", "around", "segment_total")))
    if args.fallback:
        print("\nnew code without numba (numpy path), wall ms: project / back-map / around the network / whole; "
              "peak MB")
        for num_points, (shape, grid, medians, memory) in results.items():
            row = medians["wall"]["fallback"]
            print(f"  {shape[0] * shape[1]:>9,}: {row['project']:.1f} / {row['back_map']:.1f} / {row['around']:.1f} / "
                  f"{row['segment_total']:.1f}; {memory['fallback']:.0f} MB")


if __name__ == "__main__":
    main()
