"""Stage 1 and its inverse: grid fitting, the resolution rule, highest-point-wins, and exact back-mapping."""

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.projection import (cells_to_labels, choose_pixel_size, cloud_to_depth, fit_grid, labels_to_cells,
                               mask_to_labels)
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
