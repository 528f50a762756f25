"""Stage 1 and its inverse: grid fitting, the resolution rule, highest-point-wins, and exact back-mapping."""

import numpy as np
import pytest

from binseg._checks import FrameFitError, GridSizeError, InputError, UnitsError
from binseg.projection import (cells_to_labels, choose_pixel_size, cloud_to_depth, fit_grid, labels_to_cells,
                               mask_to_labels)
from binseg.projection.grid import robust_extent
from binseg.types import BACKGROUND, IGNORE, WORKPIECE, Grid


def test_two_points_in_one_cell_highest_wins():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=0.01, shape=(2, 2))
    points = np.array([[0.001, 0.001, 0.30],   # cell (0, 0)
                       [0.002, -0.003, 0.50],  # cell (0, 0), higher: wins
                       [0.011, 0.009, 0.10],   # cell (1, 1)
                       [np.nan, 0.0, 1.0],     # missing: never projected
                       [0.5, 0.5, 2.0]],       # outside the grid
                      dtype=np.float32)
    depth_map = cloud_to_depth(points, grid)
    assert depth_map.depth[0, 0] == pytest.approx(0.5)
    assert depth_map.depth[1, 1] == pytest.approx(0.1)
    assert np.isnan(depth_map.depth[0, 1]) and np.isnan(depth_map.depth[1, 0])
    assert depth_map.winner.tolist() == [[1, -1], [-1, 2]]
    assert depth_map.point_cell.tolist() == [0, 0, 3, -1, -1]
    assert depth_map.is_empty.tolist() == [[False, True], [True, False]]


def test_ties_go_to_the_larger_index():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(1, 1))
    depth_map = cloud_to_depth(np.array([[0, 0, 1.0], [0.1, 0, 1.0], [0.2, 0, 0.5]], np.float32), grid)
    assert depth_map.winner[0, 0] == 1


def test_cell_rounding_uses_cell_centres():
    # Cell (0, 0) is centred at the origin, so it covers [-r/2, r/2).
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=0.002, shape=(1, 3))
    cells = grid.cells_of(np.array([[-0.00099, 0], [0.00099, 0], [0.0011, 0], [0.0049, 0], [0.0051, 0]]))
    assert cells.tolist() == [0, 0, 1, 2, -1]


def test_fit_grid_covers_every_finite_point():
    rng = np.random.default_rng(3)
    points = rng.uniform([-0.2, 0.1, 0], [0.3, 0.35, 0.1], (5000, 3)).astype(np.float32)
    points[::50] = np.nan
    grid = fit_grid(points, pixel_size=0.001, frame_size=800)
    cells = grid.cells_of(points)
    finite = np.isfinite(points).all(axis=1)
    assert (cells[finite] >= 0).all() and (cells[~finite] == -1).all()
    span_x = np.nanmax(points[:, 0]) - np.nanmin(points[:, 0])
    assert grid.shape[1] == int(np.floor(span_x / 0.001 + 0.5)) + 1


def test_paper_rule_doubles_only_when_both_sides_exceed():
    assert choose_pixel_size((0.9, 0.9), pixel_size=0.001, frame_size=800) == 0.002
    assert choose_pixel_size((0.9, 0.5), pixel_size=0.001, frame_size=800) == 0.001  # one side cropped
    assert choose_pixel_size((0.79, 0.79), pixel_size=0.001, frame_size=800) == 0.001
    assert choose_pixel_size((0.9, 0.9), pixel_size=0.001, frame_size=800, rule="fixed") == 0.001


def test_auto_rule_picks_smallest_listed_size_that_fits():
    # 1.2 m at 1.5 mm is 801 cells: too many for 800; 2 mm gives 601.
    assert choose_pixel_size((1.2, 1.0), pixel_size=0.001, frame_size=800, rule="auto") == 0.002
    assert choose_pixel_size((0.2, 0.2), pixel_size=0.001, frame_size=256, rule="auto") == 0.001
    with pytest.raises(InputError, match="does not fit"):
        choose_pixel_size((50.0, 1.0), pixel_size=0.001, frame_size=256, rule="auto")


def test_frame_growth_keeps_the_pixel_within_its_limit():
    # 1.2 m needs 301 cells at 4 mm (> 288), so frame 288 takes 5 mm (241 cells); growth keeps 4 mm (a 320 frame).
    grow = dict(pixel_size=0.002, frame_size=288, rule="auto", max_pixel_size=0.004, max_frame_size=416)
    assert choose_pixel_size((1.2, 1.0), pixel_size=0.002, frame_size=288, rule="auto") == 0.005
    assert choose_pixel_size((1.2, 1.0), **grow) == 0.004
    # Within the limit at 288 already: growth changes nothing (0.7 m: 351 cells at 2 mm, 281 at 2.5 mm).
    assert choose_pixel_size((0.7, 0.5), **grow) == choose_pixel_size((0.7, 0.5), pixel_size=0.002, frame_size=288,
                                                                      rule="auto") == 0.0025
    # 1.8 m needs 451 cells at 4 mm (> 416): the smallest size that fits 416 is 5 mm (361 cells), not 8 mm.
    assert choose_pixel_size((1.8, 0.4), **grow) == 0.005
    assert choose_pixel_size((1.8, 0.4), pixel_size=0.002, frame_size=288, rule="auto") == 0.008
    # 3 mm limit: 1.2 m needs 401 cells at 3 mm.
    assert choose_pixel_size((1.2, 1.0), **{**grow, "max_pixel_size": 0.003}) == 0.003
    # A cloud too wide even for max_frame_size at 10 mm is refused as before.
    with pytest.raises(InputError, match="does not fit a 416-pixel frame"):
        choose_pixel_size((5.0, 1.0), **grow)
    grid = fit_grid(np.zeros((1, 3)), roi=(0.0, 1.2, 0.0, 1.0), **grow)
    assert grid.pixel_size == 0.004 and grid.shape == (251, 301)


def test_bad_rule_and_pixel_size():
    with pytest.raises(InputError, match="pixel size rule must be one of"):
        choose_pixel_size((1, 1), rule="magic")
    with pytest.raises(InputError, match="pixel size must be a positive"):
        choose_pixel_size((1, 1), pixel_size=0.0)
    with pytest.raises(InputError, match="not a multiple of 32"):
        choose_pixel_size((1, 1), frame_size=500)


def test_round_trip_every_point_gets_its_cells_label():
    rng = np.random.default_rng(7)
    points = rng.uniform(0, 0.05, (4000, 3)).astype(np.float32)
    grid = fit_grid(points, pixel_size=0.002, frame_size=32)
    depth_map = cloud_to_depth(points, grid)
    mask = rng.random(grid.shape) < 0.5
    labels = mask_to_labels(mask, depth_map)
    # Independent check: compute each point's row/col by hand.
    col = np.floor((points[:, 0] - grid.origin_xy[0]) / grid.pixel_size + 0.5).astype(int)
    row = np.floor((points[:, 1] - grid.origin_xy[1]) / grid.pixel_size + 0.5).astype(int)
    assert np.array_equal(labels, mask[row, col].astype(np.uint8))


def test_labels_to_cells_takes_the_highest_point_and_round_trips():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(1, 3))
    points = np.array([[0, 0, 1.0], [0, 0, 2.0], [1, 0, 5.0]], np.float32)
    depth_map = cloud_to_depth(points, grid)
    point_labels = np.array([BACKGROUND, WORKPIECE, BACKGROUND], np.uint8)
    cells = labels_to_cells(point_labels, depth_map)
    assert cells.tolist() == [[WORKPIECE, BACKGROUND, IGNORE]]
    # All points of a cell get the cell's label back, not only the highest.
    assert mask_to_labels(cells == WORKPIECE, depth_map).tolist() == [1, 1, 0]
    assert cells_to_labels(np.array([1, 0, 1]), np.array([2, -1, 0])).tolist() == [1, BACKGROUND, 1]


def test_mask_shape_must_match_grid():
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=1.0, shape=(2, 3))
    depth_map = cloud_to_depth(np.zeros((1, 3), np.float32), grid)
    with pytest.raises(InputError, match=r"mask shape \(3, 2\) does not match grid shape \(2, 3\)"):
        mask_to_labels(np.zeros((3, 2), bool), depth_map)
    with pytest.raises(InputError, match="point labels must have shape"):
        labels_to_cells(np.zeros(5, np.uint8), depth_map)
    with pytest.raises(InputError, match=r"points must have shape \(N, 3\)"):
        cloud_to_depth(np.zeros((4, 2), np.float32), grid)


def test_fit_grid_uses_the_roi_not_the_points():
    points = np.array([[0.0, 0.0, 0.0], [0.5, 0.4, 0.1]], np.float32)
    grid = fit_grid(points, pixel_size=0.002, frame_size=64, rule="fixed", roi=(0.1, 0.2, 0.05, 0.11))
    # (0.2 - 0.1) / 0.002 = 50 -> 51 columns; (0.11 - 0.05) / 0.002 = 30 -> 31 rows; origin at the roi's corner
    assert grid.origin_xy == (0.1, 0.05) and grid.shape == (31, 51)
    assert grid.cells_of(points).tolist() == [-1, -1]  # both points lie outside the roi
    with pytest.raises(InputError, match="roi must be"):
        fit_grid(points, roi=(0.2, 0.1, 0.0, 0.1))


def test_cells_of_rounds_in_float64():
    # 0.5 mm cells 1.5-2.5 m from the origin: float32 arithmetic puts some points in a neighbouring cell.
    rng = np.random.default_rng(5)
    points = rng.uniform(1.5, 2.5, (200_000, 3)).astype(np.float32)
    grid = Grid(origin_xy=(1.5, 1.5), pixel_size=0.0005, shape=(2001, 2001))
    xy = points[:, :2].astype(np.float64)  # independent float64 computation from the same float32 values
    col = np.floor((xy[:, 0] - 1.5) / 0.0005 + 0.5).astype(np.int64)
    row = np.floor((xy[:, 1] - 1.5) / 0.0005 + 0.5).astype(np.int64)
    assert np.array_equal(grid.cells_of(points), row * 2001 + col)


def _bin_points(rng, num=20_000):
    return rng.uniform([-0.3, -0.2, 0.0], [0.3, 0.2, 0.1], (num, 3)).astype(np.float32)


@pytest.mark.parametrize("distance", [0.1, 2.0, 4.0, 15.0, 1e4])
def test_stray_points_do_not_decide_the_grid(distance):
    rng = np.random.default_rng(8)
    points = _bin_points(rng)
    clean = fit_grid(points, pixel_size=0.002, frame_size=512, rule="fixed")
    strays = np.array([[0.3 + distance, 0.0, 0.05], [-0.3, -0.2 - distance, 2.0], [0.0, 0.0, 0.0]], np.float32)
    assert fit_grid(np.vstack([points, strays]), pixel_size=0.002, frame_size=512, rule="fixed") == clean
    x_min, x_max, y_min, y_max = robust_extent(np.vstack([points, strays]))
    assert (x_min, x_max) == (float(points[:, 0].min()), float(points[:, 0].max()))
    assert (y_min, y_max) == (float(points[:, 1].min()), float(points[:, 1].max()))


def test_one_percent_outliers_up_to_20_m_leave_the_extent_within_a_coarse_cell():
    rng = np.random.default_rng(9)
    points = _bin_points(rng)
    outliers = rng.uniform([-20, -20, -5], [20, 20, 5], (200, 3)).astype(np.float32)  # 1 %
    x_min, x_max, y_min, y_max = robust_extent(np.vstack([points, outliers]))
    # A stray that happens to touch the bin's coarse cells (0.6 m / 64 ~ 1 cm) may widen it by a cell or two.
    assert x_min == pytest.approx(-0.3, abs=0.02) and x_max == pytest.approx(0.3, abs=0.02)
    assert y_min == pytest.approx(-0.2, abs=0.02) and y_max == pytest.approx(0.2, abs=0.02)


def test_extent_keeps_every_point_of_a_clean_cloud_and_of_two_bins():
    rng = np.random.default_rng(10)
    points = _bin_points(rng)
    second = points + np.float32([1.0, 0.0, 0.0])  # a neighbouring bin 0.4 m away: scene, not stray
    both = np.vstack([points, second])
    assert robust_extent(both) == (float(both[:, 0].min()), float(both[:, 0].max()),
                                   float(both[:, 1].min()), float(both[:, 1].max()))


def test_too_many_cells_and_wrong_units_are_refused_by_type():
    points = _bin_points(np.random.default_rng(11))
    with pytest.raises(GridSizeError, match="--pixel-size"):
        fit_grid(points, pixel_size=1e-6, frame_size=512, rule="fixed")
    with pytest.raises(UnitsError, match="--units mm"):
        fit_grid(points * 1000, pixel_size=0.002, frame_size=512, rule="fixed")
    with pytest.raises(GridSizeError):
        fit_grid(points, pixel_size=1e-5, frame_size=512, rule="fixed", roi=(0, 45, 0, 45))
    with pytest.raises(FrameFitError, match="does not fit"):
        fit_grid(points * 30, pixel_size=0.001, frame_size=32, rule="auto")
