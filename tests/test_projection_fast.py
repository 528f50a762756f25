"""The compiled projection (binseg.projection._kernels, numba) against the numpy path and against an
independent reference: a lexsort over (cell, height, index), with every cell computed by hand in float64.

Clouds with many exact height ties, NaN / inf rows (whole rows and single coordinates), points outside the
grid or the roi, points on cell borders, float32 and float64, organized and non-contiguous arrays."""

import numpy as np
import pytest

from binseg.config import PreprocessConfig
from binseg.pipeline import preprocess
from binseg.projection import _kernels, cells_to_labels, cloud_to_depth, fit_grid, mask_to_labels
from binseg.projection.grid import _robust_extent_compiled, _robust_extent_numpy, robust_extent
from binseg.projection.ortho import _cells_to_labels_numpy, _cloud_to_depth_numpy
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, IGNORE, Grid, PointCloud, finite_rows

KERNELS = _kernels.get()
needs_numba = pytest.mark.skipif(KERNELS is None, reason="numba not installed (or BINSEG_NUMBA=0)")


@pytest.fixture
def without_numba(monkeypatch):
    """Run the numpy path, as where numba is not installed."""
    monkeypatch.setitem(_kernels._STATE, "kernels", None)


def reference_projection(points: np.ndarray, grid: Grid):
    """(depth, winner, point_cell) by sorting: within each cell, by float32 height, then by index; the
    last point of a cell wins. A row is projected when its three coordinates are finite."""
    points = np.asarray(points)
    rows, cols = grid.shape
    with np.errstate(invalid="ignore", over="ignore"):
        col = np.floor((points[:, 0].astype(np.float64) - grid.origin_xy[0]) / grid.pixel_size + 0.5)
        row = np.floor((points[:, 1].astype(np.float64) - grid.origin_xy[1]) / grid.pixel_size + 0.5)
        inside = np.isfinite(points).all(axis=1) & (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    point_cell = np.full(len(points), -1, np.int64)
    point_cell[inside] = row[inside].astype(np.int64) * cols + col[inside].astype(np.int64)
    index = np.flatnonzero(inside)
    height = points[index, 2].astype(np.float32)
    order = np.lexsort((index, height, point_cell[index]))  # the last key sorts first
    cells = point_cell[index][order]
    last = np.append(cells[1:] != cells[:-1], True)
    winner = np.full(grid.num_cells, -1, np.int64)
    depth = np.full(grid.num_cells, np.nan, np.float32)
    winner[cells[last]] = index[order][last]
    depth[cells[last]] = height[order][last]
    return depth.reshape(grid.shape), winner.reshape(grid.shape), point_cell


def awkward_cloud(seed: int, num: int = 4000, dtype=np.float32) -> tuple[np.ndarray, Grid]:
    """Points on a 2 mm grid 0.3 m across, heights on a 1 mm ladder (many exact ties, -0.0 and 0.0 among
    them), some on cell borders, some outside the grid, NaN and inf rows and single coordinates; the grid
    is a roi inside the points."""
    rng = np.random.default_rng(seed)
    pixel = 0.002
    xy = rng.uniform(-0.02, 0.32, (num, 2))
    on_border = rng.random(num) < 0.1  # exactly half a cell from a centre (as exact as the dtype allows)
    xy[on_border] = (np.round(xy[on_border] / pixel) + 0.5) * pixel
    z = rng.integers(0, 6, num) * 0.001 + (rng.random(num) < 0.02) * rng.uniform(-1, 1, num)
    z[rng.random(num) < 0.05] = -0.0  # ties with 0.0 of the other sign
    points = np.column_stack([xy, z]).astype(dtype)
    points[rng.random(num) < 0.05] = np.nan                      # missing rows
    points[rng.random(num) < 0.01, 2] = np.nan                   # missing height only
    points[rng.random(num) < 0.01, 0] = np.nan                   # missing x only
    points[rng.random(num) < 0.005, 1] = np.inf
    points[rng.random(num) < 0.005, 2] = -np.inf
    points[rng.choice(num, 5)] = points[rng.choice(num, 5)]      # duplicated points: full ties
    grid = Grid(origin_xy=(0.01, 0.0), pixel_size=pixel, shape=(140, 145))
    return points, grid


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("seed", range(6))
def test_projection_equals_the_lexsort_reference(seed, dtype, without_numba):
    points, grid = awkward_cloud(seed, dtype=dtype)
    depth, winner, point_cell = reference_projection(points, grid)
    numpy_map = _cloud_to_depth_numpy(points, grid)
    assert np.array_equal(numpy_map.depth, depth, equal_nan=True)
    assert np.array_equal(numpy_map.winner, winner)
    assert np.array_equal(numpy_map.point_cell, point_cell)
    assert np.array_equal(cloud_to_depth(points, grid).winner, winner)  # without numba: the numpy path


@needs_numba
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("seed", range(6))
def test_compiled_projection_equals_reference_and_numpy(seed, dtype):
    points, grid = awkward_cloud(seed, num=3000 + 517 * seed, dtype=dtype)  # not a multiple of the chunk
    depth, winner, point_cell = reference_projection(points, grid)
    compiled = cloud_to_depth(points, grid)
    numpy_map = _cloud_to_depth_numpy(points, grid)
    for result in (compiled, numpy_map):
        assert np.array_equal(result.depth, depth, equal_nan=True)
        assert np.array_equal(result.winner, winner)
        assert np.array_equal(result.point_cell, point_cell)
    # Bit for bit, signed zeros included: a cell's depth is its winner's float32 height.
    height = points[:, 2].astype(np.float32)
    has_point = winner >= 0
    for result in (compiled, numpy_map):
        assert np.array_equal(result.depth[has_point].view(np.uint32), height[winner[has_point]].view(np.uint32))
    assert compiled.depth.dtype == np.float32 and compiled.point_cell.dtype == np.int64


@needs_numba
def test_compiled_projection_of_organized_and_non_contiguous_clouds():
    points, grid = awkward_cloud(11, num=60 * 70)
    organized = points.reshape(60, 70, 3)
    with_intensity = np.concatenate([points, np.ones((len(points), 1), np.float32)], axis=1)
    strided = with_intensity[:, :3]
    assert not strided.flags.c_contiguous
    depth, winner, point_cell = reference_projection(points, grid)
    for cloud in (organized.reshape(-1, 3), strided):
        result = cloud_to_depth(cloud, grid)
        assert np.array_equal(result.winner, winner) and np.array_equal(result.point_cell, point_cell)
        assert np.array_equal(result.depth, depth, equal_nan=True)


@needs_numba
def test_ties_go_to_the_larger_index_in_every_cell():
    # 50 cells, 40 points each at the same height: the last point of each cell wins.
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(5, 10))
    cells = np.tile(np.arange(50), 40)
    points = np.column_stack([cells % 10, cells // 10, np.full(len(cells), 0.25)]).astype(np.float32)
    result = cloud_to_depth(points, grid)
    assert np.array_equal(result.winner.ravel(), np.arange(50) + 39 * 50)
    assert (result.depth == np.float32(0.25)).all()


def test_a_row_with_only_its_height_missing_is_not_projected():
    # It once emptied its cell (NaN won np.maximum.at) while point_cell still placed it there.
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(1, 2))
    points = np.array([[0, 0, 1.0], [0, 0, np.nan], [1, 0, np.inf], [1, 0, 2.0]], np.float32)
    for result in (cloud_to_depth(points, grid), _cloud_to_depth_numpy(points, grid)):
        assert result.point_cell.tolist() == [0, -1, -1, 1]
        assert result.depth.tolist() == [[1.0, 2.0]] and result.winner.tolist() == [[0, 3]]


@needs_numba
@pytest.mark.parametrize("seed", range(4))
def test_cells_to_labels_compiled_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    point_cell = rng.integers(-1, 300, 5000)
    cell_labels = rng.integers(0, 2, 300).astype(np.uint8)
    for outside in (BACKGROUND, IGNORE):
        expected = _cells_to_labels_numpy(cell_labels, point_cell, outside_label=outside)
        assert np.array_equal(cells_to_labels(cell_labels, point_cell, outside_label=outside), expected)
    assert cells_to_labels(np.array([1, 0, 1]), np.array([2, -1, 0])).tolist() == [1, BACKGROUND, 1]
    with pytest.raises(IndexError, match="only 300 cells"):
        cells_to_labels(cell_labels, np.array([0, 300]))


@needs_numba
def test_mask_to_labels_compiled_equals_numpy_on_a_projection():
    points, grid = awkward_cloud(3)
    depth_map = cloud_to_depth(points, grid)
    mask = np.random.default_rng(3).random(grid.shape) < 0.5
    expected = _cells_to_labels_numpy(mask.astype(np.uint8).ravel(), depth_map.point_cell)
    assert np.array_equal(mask_to_labels(mask, depth_map), expected)


def _strayed_bin(seed: int, num: int, dtype=np.float32) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.uniform([-0.3, -0.2, 0.0], [0.3, 0.2, 0.1], (num, 3))
    strays = rng.uniform(-3, 3, (num // 200, 3))                 # flying pixels, 0.5 % of the points
    near = rng.uniform([0.31, -0.2, 0], [0.33, 0.2, 0.1], (num // 300, 3))  # a thin strip touching the bin
    cloud = np.vstack([points, strays, near])[rng.permutation(num + num // 200 + num // 300)].astype(dtype)
    cloud[rng.random(len(cloud)) < 0.1] = np.nan
    return cloud


@needs_numba
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("num", [1, 2, 50, 20_000, 150_000])
def test_compiled_robust_extent_equals_numpy(num, dtype):
    points = _strayed_bin(num, num, dtype)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        points[0] = (0.1, 0.2, 0.0)
        finite = np.isfinite(points).all(axis=1)
    expected = _robust_extent_numpy(points[finite])
    assert _robust_extent_compiled(points, KERNELS) == expected
    assert _robust_extent_compiled(points, KERNELS, finite) == expected
    assert robust_extent(points[finite]) == expected


@needs_numba
def test_compiled_robust_extent_of_a_cloud_in_one_spot_and_of_many_groups():
    spot = np.tile(np.float32([[0.5, -0.25, 0.0]]), (1000, 1))
    assert _robust_extent_compiled(spot, KERNELS) == _robust_extent_numpy(spot) == (0.5, 0.5, -0.25, -0.25)
    rng = np.random.default_rng(4)
    clumps = np.vstack([rng.normal(centre, 0.01, (300, 3)) for centre in rng.uniform(-1, 1, (30, 3))])
    assert _robust_extent_compiled(clumps, KERNELS) == _robust_extent_numpy(clumps)


@pytest.mark.parametrize("rule", ["paper", "auto", "fixed"])
def test_fit_grid_with_and_without_numba_and_finite(rule, monkeypatch):
    points = _strayed_bin(5, 60_000)
    options = dict(pixel_size=0.002, frame_size=256, rule=rule)
    grid = fit_grid(points, **options)
    assert fit_grid(points, finite=finite_rows(points), **options) == grid
    monkeypatch.setitem(_kernels._STATE, "kernels", None)
    assert fit_grid(points, **options) == grid
    assert fit_grid(points, finite=finite_rows(points), **options) == grid


def test_fit_grid_refuses_a_finite_mask_of_the_wrong_length():
    from binseg._checks import InputError

    with pytest.raises(InputError, match=r"finite must have shape \(3,\)"):
        fit_grid(np.zeros((3, 3), np.float32), finite=np.ones(2, bool))


@needs_numba
def test_finite_rows_compiled_equals_the_column_sum_rule():
    values = np.array([0.0, 1.0, -2.5, np.nan, np.inf, -np.inf, 3e38, -3e38], np.float32)
    grid = np.stack(np.meshgrid(values, values, values, indexing="ij"), axis=-1).reshape(-1, 3)
    for points in (grid, grid.astype(np.float64), grid[::-1]):  # grid[::-1]: not C-contiguous
        with np.errstate(invalid="ignore", over="ignore"):
            expected = np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])
        assert np.array_equal(finite_rows(points), expected)
    assert not finite_rows(np.float32([[3e38, 3e38, 0.0]]))[0]  # the sum overflows in float32
    assert finite_rows(np.float64([[3e38, 3e38, 0.0]]))[0]


@needs_numba
def test_every_nth_true_equals_flatnonzero():
    rng = np.random.default_rng(6)
    for size in (0, 1, 7, 8, 9, 100, 4099):
        for fraction in (0.0, 0.3, 1.0):
            mask = rng.random(size) < fraction
            for step in (1, 3, 8, 50):
                expected = np.flatnonzero(mask)[::step]
                out = np.empty(len(expected), np.int64)
                assert KERNELS["every_nth_true"](mask, step, out) == len(expected)
                assert np.array_equal(out, expected)


@needs_numba
def test_preprocess_of_an_organized_scan_is_the_same_with_and_without_numba(monkeypatch):
    scene = make_toy_scene(bin_size=(0.3, 0.2), spacing=0.0007, jitter=0.5, dropout=0.0, num_parts=8,
                           noise_std=0.0003, seed=2)
    points = scene.points.copy()
    points[np.random.default_rng(2).random(len(points)) < 0.2] = np.nan
    shape = (int(0.2 / 0.0007) + 1, int(0.3 / 0.0007) + 1)
    cloud = PointCloud(points, organized_shape=shape, labels=scene.labels)
    config = PreprocessConfig(frame_size=256, pixel_size=0.001, pixel_size_rule="auto")
    fast = preprocess(cloud, config)
    monkeypatch.setitem(_kernels._STATE, "kernels", None)
    slow = preprocess(PointCloud(points, organized_shape=shape, labels=scene.labels), config)
    assert fast.depth_map.grid == slow.depth_map.grid
    assert np.array_equal(fast.depth_map.winner, slow.depth_map.winner)
    assert np.array_equal(fast.depth_map.point_cell, slow.depth_map.point_cell)
    assert np.array_equal(fast.network_input, slow.network_input)
    assert np.array_equal(fast.frame_labels, slow.frame_labels)


def test_is_valid_is_computed_once_and_read_only():
    cloud = PointCloud(np.array([[0, 0, 0], [np.nan, 0, 0]], np.float32))
    assert cloud.is_valid is cloud.is_valid
    assert cloud.is_valid.tolist() == [True, False]
    with pytest.raises(ValueError):
        cloud.is_valid[0] = False


@pytest.fixture
def split_over_threads(monkeypatch):
    """The kernels split even small clouds over 3 threads (as they split millions of points over the cores)."""
    monkeypatch.setenv("BINSEG_THREADS", "3")
    monkeypatch.setattr(_kernels, "MIN_POINTS_PER_THREAD", 100)
    monkeypatch.setattr(_kernels, "MIN_POINTS_PER_CELL", 0)


@needs_numba
@pytest.mark.parametrize("seed", range(4))
def test_projection_split_over_threads_equals_the_reference(seed, split_over_threads):
    points, grid = awkward_cloud(seed, num=3000 + 517 * seed)
    assert _kernels.num_parts(len(points), grid.num_cells) == 3
    depth, winner, point_cell = reference_projection(points, grid)
    result = cloud_to_depth(points, grid)
    assert np.array_equal(result.winner, winner) and np.array_equal(result.point_cell, point_cell)
    assert np.array_equal(result.depth, depth, equal_nan=True)
    labels = np.random.default_rng(seed).integers(0, 2, grid.num_cells).astype(np.uint8)
    assert np.array_equal(cells_to_labels(labels, result.point_cell),
                          np.where(point_cell >= 0, labels[np.maximum(point_cell, 0)], 0))


@needs_numba
def test_ties_across_thread_parts_go_to_the_larger_index(split_over_threads):
    # Every cell's points are spread over all three parts at one height (and signed zeros): the last wins.
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(5, 10))
    cells = np.tile(np.arange(50), 40)
    heights = np.where(np.arange(len(cells)) % 2 == 0, 0.0, -0.0)
    points = np.column_stack([cells % 10, cells // 10, heights]).astype(np.float32)
    result = cloud_to_depth(points, grid)
    assert np.array_equal(result.winner.ravel(), np.arange(50) + 39 * 50)
    winners_height = points[result.winner.ravel(), 2]
    assert np.array_equal(result.depth.ravel().view(np.uint32), winners_height.view(np.uint32))


@needs_numba
@pytest.mark.parametrize("num", [20_000, 150_000])
def test_robust_extent_split_over_threads_equals_numpy(num, split_over_threads):
    points = _strayed_bin(num, num)
    finite = np.isfinite(points).all(axis=1)
    assert _robust_extent_compiled(points, KERNELS, finite) == _robust_extent_numpy(points[finite])
