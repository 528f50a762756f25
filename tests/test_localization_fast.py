"""The compiled bin detection (binseg.localization._compiled, numba) against the numpy code beside each call
(bin.py, extent.py, plane.py, run with the kernels switched off) and, where one is short enough, against an
independent brute-force reference: equal bit for bit.

Inputs with empty cells, NaN and inf rows (whole rows and single coordinates), points on cell borders and
off the grid, single points and single cells, float32 and float64."""

import heapq

import numpy as np
import pytest

from binseg.localization import bin as bin_module
from binseg.localization import detect_bin, robust_extent
from binseg.localization.plane import upward_planes
from binseg.localization.scenes import ToteScene, make_tote_scene
from binseg.projection import _kernels
from binseg.types import Grid

KERNELS = _kernels.get()
pytestmark = pytest.mark.skipif(KERNELS is None, reason="numba not installed (or BINSEG_NUMBA=0)")


def both(function, *args, **kwargs):
    """(compiled result, numpy result) of one call."""
    compiled = function(*args, **kwargs)
    saved = _kernels._STATE["kernels"]
    _kernels._STATE["kernels"] = None
    try:
        plain = function(*args, **kwargs)
    finally:
        _kernels._STATE["kernels"] = saved
    return compiled, plain


def awkward_points(seed: int, num: int, dtype=np.float64, *, pixel: float = 0.004) -> np.ndarray:
    """(num, 3) points 0.3 m across on a 1 mm height ladder (ties), a tenth exactly on cell borders of a
    `pixel` grid at the origin, some far off, NaN / inf rows and single coordinates, a few spikes."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.02, 0.32, (num, 2))
    on_border = rng.random(num) < 0.1
    xy[on_border] = (np.round(xy[on_border] / pixel) + 0.5) * pixel
    z = rng.integers(0, 40, num) * 0.001 + (rng.random(num) < 0.03) * 0.1
    points = np.column_stack([xy, z])
    points[rng.random(num) < 0.02] = [5.0, -3.0, 0.0]
    bad = rng.random(num) < 0.05
    points[bad, rng.integers(0, 3, int(bad.sum()))] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    points[rng.random(num) < 0.03] = np.nan
    return points.astype(dtype)


def assert_same_image(a, b):
    assert np.array_equal(a.top, b.top, equal_nan=True)
    assert np.array_equal(a.mean, b.mean, equal_nan=True)
    assert np.array_equal(a.point_cell, b.point_cell)
    assert a.points is b.points or np.array_equal(a.points, b.points)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("num, max_points", [(5000, 1000), (5000, 100_000), (1, 10), (0, 10)])
def test_subsample_matches_numpy(dtype, num, max_points):
    points = awkward_points(0, num, dtype)
    compiled, plain = both(bin_module._subsample, points, max_points)
    assert compiled.dtype == plain.dtype == np.float64
    assert np.array_equal(compiled, plain)
    assert np.isfinite(compiled).all()


def test_subsample_of_an_organized_cloud_with_nan_rows():
    points = awkward_points(1, 40 * 50, np.float32).reshape(40, 50, 3)
    points[::3] = np.nan
    compiled, plain = both(bin_module._subsample, points, 300)
    assert np.array_equal(compiled, plain) and len(compiled) > 0


@pytest.mark.parametrize("pixel, shape", [(0.004, (60, 70)), (0.01, (3, 40)), (0.004, (1, 1))])
def test_height_image_matches_numpy_and_a_per_cell_reference(pixel, shape):
    points = awkward_points(2, 4000, pixel=pixel)
    points = points[np.isfinite(points).all(axis=1)]   # _height_image bins finite float64 points
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=pixel, shape=shape)
    compiled, plain = both(bin_module._height_image, points, grid)
    assert_same_image(compiled, plain)
    # Independently: each cell's highest and mean z by a loop over its points, before dropping spikes.
    col = np.floor(points[:, 0] / pixel + 0.5)
    row = np.floor(points[:, 1] / pixel + 0.5)
    inside = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    expected_cell = np.where(inside, row * shape[1] + col, -1).astype(np.int64)
    assert np.array_equal(compiled.point_cell, expected_cell)
    for cell in np.unique(expected_cell[expected_cell >= 0])[:50]:
        r, c = divmod(int(cell), shape[1])
        z = points[expected_cell == cell, 2]
        if np.isfinite(compiled.top[r, c]):
            assert compiled.top[r, c] == z.max()
            assert compiled.mean[r, c] == pytest.approx(z.mean(), abs=1e-15)


def test_height_image_of_one_point_and_of_none():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=0.01, shape=(3, 3))
    alone = np.array([[0.01, 0.01, 0.5]])
    compiled, plain = both(bin_module._height_image, alone, grid)
    assert_same_image(compiled, plain)
    assert np.isnan(compiled.top).all()    # no measured neighbour: a spike
    pair = np.array([[0.01, 0.01, 0.5], [0.02, 0.01, 0.49]])
    compiled, plain = both(bin_module._height_image, pair, grid)
    assert_same_image(compiled, plain)
    assert compiled.top[1, 1] == 0.5 and compiled.top[1, 2] == 0.49 and np.isnan(compiled.top[0]).all()
    compiled, plain = both(bin_module._height_image, np.zeros((0, 3)), grid)
    assert_same_image(compiled, plain)
    assert np.isnan(compiled.top).all() and len(compiled.point_cell) == 0


def test_height_image_drops_a_spike_as_numpy_does():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=0.01, shape=(3, 3))
    rows, cols = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    flat = np.column_stack([cols.ravel() * 0.01, rows.ravel() * 0.01, np.zeros(9)])
    flat[4, 2] = 0.0200001   # just above the 2 cm jump over its neighbours: a spike
    compiled, plain = both(bin_module._height_image, flat, grid)
    assert_same_image(compiled, plain)
    assert np.isnan(compiled.top[1, 1]) and (compiled.top[0] == 0.0).all()
    flat[4, 2] = 0.0199999   # just below it: kept
    compiled, plain = both(bin_module._height_image, flat, grid)
    assert_same_image(compiled, plain)
    assert compiled.top[1, 1] == 0.0199999


@pytest.mark.parametrize("seed", range(4))
def test_pixel_for_matches_numpy(seed):
    points = awkward_points(seed, 3000)
    points = points[np.isfinite(points).all(axis=1)]
    compiled, plain = both(bin_module._pixel_for, points[:, :2], np.array([0.0, 0.0]), np.array([0.3, 0.3]), 1.5)
    assert compiled == plain


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("num, max_points", [(6000, 500), (6000, 100_000), (100_000, 1000), (1, 5)])
def test_near_points_matches_numpy(dtype, num, max_points):
    points = awkward_points(3, num, dtype)
    low, high = np.array([0.05, 0.004]), np.array([0.2, 0.25])   # 0.004: a cell border
    compiled, plain = both(bin_module._near_points, points, low, high, max_points)
    assert compiled.dtype == plain.dtype == np.float64
    assert np.array_equal(compiled, plain)


def test_in_box_keeps_the_bounds():
    points = np.array([[0.0, 0.0, 1.0], [0.1, 0.1, 2.0], [0.1000001, 0.0, 3.0], [0.05, -0.01, 4.0]])
    compiled, plain = both(bin_module._in_box, points, np.array([0.0, 0.0]), np.array([0.1, 0.1]))
    assert np.array_equal(compiled, plain)
    assert compiled[:, 2].tolist() == [1.0, 2.0]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("seed", range(3))
def test_robust_extent_matches_numpy(dtype, seed):
    points = awkward_points(seed, 30_000, dtype)
    compiled, plain = both(robust_extent, points, max_points=20_000)
    assert compiled == plain
    compiled, plain = both(robust_extent, points[:5])
    assert compiled == plain


def spill_reference(top: np.ndarray, exits: np.ndarray) -> np.ndarray:
    """Per cell, the lowest over 4-connected paths to a way out (an edge cell, a cell without data or an
    exit: -inf) of the highest height on the path, the way out's included: Dijkstra on the minimax cost."""
    height = np.where(np.isfinite(top) & ~exits, top, -np.inf).astype(np.float32)
    rows, cols = height.shape
    best = np.full((rows, cols), np.inf, np.float32)
    heap = []
    for r in range(rows):
        for c in range(cols):
            if r in (0, rows - 1) or c in (0, cols - 1) or height[r, c] == -np.inf:
                best[r, c] = height[r, c]
                heap.append((float(height[r, c]), r, c))
    heapq.heapify(heap)
    while heap:
        level, r, c = heapq.heappop(heap)
        if level > best[r, c]:
            continue
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < rows and 0 <= nc < cols:
                reached = max(np.float32(level), height[nr, nc])
                if reached < best[nr, nc]:
                    best[nr, nc] = reached
                    heapq.heappush(heap, (float(reached), nr, nc))
    return best


def random_heights(rng, shape, missing: float) -> np.ndarray:
    top = rng.integers(0, 9, shape).astype(np.float64) * 0.01   # many ties
    top[rng.random(shape) < missing] = np.nan
    return top


@pytest.mark.parametrize("seed", range(40))
def test_spill_heights_match_numpy_and_the_minimax_paths(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(1, 25, 2))
    top = random_heights(rng, shape, rng.uniform(0, 0.4))
    exits = rng.random(shape) < rng.uniform(0, 0.1)
    compiled, plain = both(bin_module._spill_heights, top, exits)
    assert compiled.dtype == plain.dtype == np.float32
    assert np.array_equal(compiled, plain)
    assert np.array_equal(compiled, spill_reference(top, exits))


def test_spill_heights_of_a_bowl_a_single_cell_and_no_data():
    bowl = np.full((5, 5), 1.0)
    bowl[1:4, 1:4] = 0.0
    bowl[2, 2] = -0.5
    compiled, plain = both(bin_module._spill_heights, bowl, np.zeros((5, 5), bool))
    assert np.array_equal(compiled, plain)
    assert (compiled[1:4, 1:4] == 1.0).all()   # water fills the bowl to its rim
    for top in (np.array([[0.3]]), np.full((3, 4), np.nan)):
        compiled, plain = both(bin_module._spill_heights, top, np.zeros(top.shape, bool))
        assert np.array_equal(compiled, plain)


@pytest.mark.parametrize("seed", range(30))
def test_pooled_spill_heights_and_fill_missing_match_numpy(seed):
    rng = np.random.default_rng(100 + seed)
    shape = tuple(int(v) for v in rng.integers(1, 30, 2))
    top = random_heights(rng, shape, rng.uniform(0, 0.95))
    exits = rng.random(shape) < rng.uniform(0, 0.3)
    for steps, fill_all in ((0, False), (1, False), (3, True), (8, False)):
        compiled, plain = both(bin_module._fill_missing, top, exits, steps=steps, fill_all=fill_all)
        assert np.array_equal(compiled, plain, equal_nan=True)
    compiled, plain = both(bin_module._pooled_spill_heights, compiled, exits | ~np.isfinite(compiled))
    assert compiled.dtype == plain.dtype and np.array_equal(compiled, plain)


def test_fill_missing_leaves_cells_without_measured_neighbours_without_data():
    """One step grows the measured cell into its 8 neighbours only; an edge cell far from it stays without
    data (cv2.dilate's default border, the lowest float32, once gave edge cells that finite height)."""
    top = np.full((3, 5), np.nan)
    top[2, 4] = 0.1
    compiled, plain = both(bin_module._fill_missing, top, np.zeros(top.shape, bool), steps=1)
    assert np.array_equal(compiled, plain, equal_nan=True)
    expected = np.full((3, 5), np.nan, np.float32)
    expected[1:, 3:] = 0.1
    assert np.array_equal(compiled, expected, equal_nan=True)
    compiled, plain = both(bin_module._fill_missing, top, np.zeros(top.shape, bool), steps=4)
    assert np.array_equal(compiled, plain) and np.all(compiled == np.float32(0.1))


@pytest.mark.parametrize("seed", range(30))
def test_fill_holes_in_surfaces_matches_numpy(seed):
    rng = np.random.default_rng(200 + seed)
    shape = tuple(int(v) for v in rng.integers(1, 50, 2))
    top = rng.random(shape) * rng.choice([0.01, 1.0, 100.0])
    top[rng.random(shape) < rng.uniform(0, 0.9)] = np.nan
    for steps in (0, 1, 2, 15):
        compiled, plain = both(bin_module._fill_holes_in_surfaces, top, steps=steps)
        assert compiled.dtype == plain.dtype == np.float64
        assert np.array_equal(compiled, plain, equal_nan=True)


def test_fill_holes_in_surfaces_fills_a_dropout_not_a_shadow():
    top = np.full((5, 6), 0.2)
    top[2, 2] = np.nan        # a dropout: 8 measured neighbours
    top[:, 5] = np.nan        # a shadow along the edge: 5 neighbours at most, 3 of them measured
    compiled, plain = both(bin_module._fill_holes_in_surfaces, top, steps=15)
    assert np.array_equal(compiled, plain, equal_nan=True)
    assert compiled[2, 2] == pytest.approx(0.2, abs=1e-6) and np.isnan(compiled[:, 5]).all()
    for top in (np.full((2, 2), 0.1), np.full((4, 4), np.nan), np.array([[np.nan]])):
        compiled, plain = both(bin_module._fill_holes_in_surfaces, top, steps=15)
        assert np.array_equal(compiled, plain, equal_nan=True)


def test_ray_cells_match_numpy():
    rng = np.random.default_rng(5)
    grid = Grid(origin_xy=(0.001, -0.002), pixel_size=0.00275, shape=(70, 90))
    origins = rng.uniform(-0.05, 0.3, (40, 2))
    origins[0] = [0.001 + 0.5 * 0.00275, -0.002]   # on a cell border
    directions = rng.normal(size=(40, 2))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t = np.arange(0.0, 0.2, 0.75 * 0.00275)
    compiled, plain = both(bin_module._ray_cells, grid, origins, directions, t)
    assert np.array_equal(compiled, plain)
    assert (compiled == -1).any() and (compiled >= 0).any()


def test_upward_planes_match_numpy():
    rng = np.random.default_rng(6)
    floor = np.column_stack([rng.uniform(0, 0.4, (3000, 2)), rng.normal(0.0, 0.001, 3000)])
    table = np.column_stack([rng.uniform(0.5, 0.9, (2000, 2)), rng.normal(-0.1, 0.001, 2000)])
    points = np.concatenate([floor, table])
    compiled, plain = both(upward_planes, points, threshold=0.005, max_planes=3, max_points=1000)
    assert len(compiled) == len(plain) == 2
    for (plane_a, inlier_a), (plane_b, inlier_b) in zip(compiled, plain):
        assert np.array_equal(plane_a, plane_b) and np.array_equal(inlier_a, inlier_b)


def assert_same_detection(a, b):
    assert a.kind == b.kind
    for name in ("floor_plane", "inner_polygon_xy", "floor_polygon_xy", "roi"):
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name
    assert (a.support_plane is None) == (b.support_plane is None)
    if a.support_plane is not None:
        assert np.array_equal(a.support_plane, b.support_plane)
    assert (a.rim_z, a.floor_z, a.confidence) == (b.rim_z, b.floor_z, b.confidence)
    strip = lambda d: {k: v for k, v in d.diagnostics.items() if k != "timings_ms"}  # noqa: E731
    assert strip(a) == strip(b)


@pytest.mark.parametrize("scene", [
    ToteScene(num_parts=12, spacing=0.003, seed=1),
    ToteScene(num_parts=3, spacing=0.004, floor_tilt_deg=(2.0, -1.0), yaw_deg=20.0, hole_fraction=0.05, seed=2),
])
def test_detect_bin_is_the_same_with_and_without_the_kernels(scene):
    points = make_tote_scene(scene)
    compiled, plain = both(detect_bin, points)
    assert compiled.kind == "bin"
    assert_same_detection(compiled, plain)
    # float64 with NaN rows, as an organized cloud
    organized = points.astype(np.float64)
    organized[::5] = np.nan
    organized = organized[: len(organized) // 100 * 100].reshape(100, -1, 3)
    compiled, plain = both(detect_bin, organized)
    assert_same_detection(compiled, plain)


def test_detect_bin_on_a_flat_surface_is_the_same_with_and_without_the_kernels():
    rng = np.random.default_rng(7)
    table = np.column_stack([rng.uniform(-0.4, 0.4, (20_000, 2)), rng.normal(0.0, 0.0005, 20_000)])
    compiled, plain = both(detect_bin, table.astype(np.float32))
    assert compiled.kind == "flat_surface"
    assert_same_detection(compiled, plain)


def test_warm_up_loads_the_kernels():
    assert bin_module.warm_up() is True


@pytest.mark.parametrize("shape", [(40, 60), (1, 1), (1, 12), (7, 1)])
def test_above_and_cell_noise_match_numpy(shape):
    rng = np.random.default_rng(8)
    grid = Grid(origin_xy=(0.1, -0.2), pixel_size=0.004, shape=shape)
    image = bin_module._HeightImage(grid=grid, top=None, mean=None, points=np.zeros((0, 3)),
                                    point_cell=np.zeros(0, np.int64))
    height = rng.normal(0.1, 0.05, shape)
    height[rng.random(shape) < 0.3] = np.nan
    plane = np.array([0.01, -0.02, 0.9997, -0.1])
    compiled, plain = both(bin_module._above, image, plane, height)
    assert np.array_equal(compiled, plain, equal_nan=True)
    compiled, plain = both(bin_module._cell_noise, height)
    assert compiled == plain


@pytest.mark.parametrize("seed", range(10))
def test_ray_runs_match_numpy(seed):
    """The walls, rims and occluders along (K, T) rays of heights (NaN: no data) with exterior probes."""
    rng = np.random.default_rng(300 + seed)
    num_rays, count = int(rng.integers(1, 30)), int(rng.integers(1, 60))
    values = rng.integers(-3, 12, (num_rays, count)) * 0.01
    values[rng.random(values.shape) < 0.15] = np.nan
    exterior = rng.random(values.shape) < 0.05
    compiled, plain = both(bin_module._wall_runs, values, exterior, 0.03)
    for a, b in zip(compiled, plain):
        assert np.array_equal(a, b)
    wall_start, wall_end, _ = compiled
    compiled, plain = both(bin_module._run_values_within, values, wall_start, wall_end, 0.02, 0.06)
    assert np.array_equal(compiled, plain)
    compiled, plain = both(bin_module._rim_runs, values, wall_start, wall_end, 0.05, 0.08)
    for a, b in zip(compiled, plain):
        assert np.array_equal(a, b)
