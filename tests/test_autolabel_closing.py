"""Section III-C: closing of the labelled depth map, and the labels it puts back on the points."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.autolabel.closing import close_labels, label_depth_map, open_labels
from binseg.projection import cloud_to_depth, fit_grid
from binseg.types import BACKGROUND, IGNORE, WORKPIECE

MAP = dict(pixel_size=0.001, pixel_size_rule="fixed", frame_size=64, fill_kernel=3)


def test_closing_fills_gaps_and_keeps_edges_and_ignore():
    labels = np.zeros((8, 8), np.uint8)
    labels[2:6, 2:6] = WORKPIECE
    labels[3, 3] = BACKGROUND      # a one-cell gap inside the part: closed
    labels[0, 7] = IGNORE          # no information: stays IGNORE
    labels[7, 0] = WORKPIECE       # an isolated speck: closing does not remove it (opening would)
    closed = close_labels(labels, kernel=3)
    expected = labels.copy()
    expected[3, 3] = WORKPIECE
    np.testing.assert_array_equal(closed, expected)
    assert labels[3, 3] == BACKGROUND  # input untouched


def test_closing_bridges_a_one_cell_crack_but_not_a_wide_one():
    labels = np.zeros((5, 9), np.uint8)
    labels[1:4, 0:4] = WORKPIECE
    labels[1:4, 5:9] = WORKPIECE   # one background column between two halves
    closed = close_labels(labels, kernel=3)
    assert (closed[1:4, 4] == WORKPIECE).all()
    wide = labels.copy()
    wide[1:4, 3:6] = BACKGROUND    # three columns: wider than the kernel
    np.testing.assert_array_equal(close_labels(wide, kernel=3), wide)
    np.testing.assert_array_equal(close_labels(wide, kernel=1), wide)


def test_opening_removes_specks_and_thin_lines_but_keeps_parts():
    labels = np.zeros((9, 10), np.uint8)
    labels[2:6, 2:6] = WORKPIECE   # a 4 x 4 part: kept
    labels[8, 0] = WORKPIECE       # a speck on the edge: removed (the edge is padded with background)
    labels[0, 3:9] = WORKPIECE     # a one-cell line (flying pixels along a rim): removed
    labels[7, 7] = IGNORE
    labels[:4, 9] = WORKPIECE      # a part 1 cell wide against the edge: removed
    expected = np.zeros_like(labels)
    expected[2:6, 2:6] = WORKPIECE
    expected[7, 7] = IGNORE
    np.testing.assert_array_equal(open_labels(labels, kernel=3), expected)
    np.testing.assert_array_equal(open_labels(labels, kernel=1), labels)
    edge_part = np.zeros((6, 6), np.uint8)
    edge_part[:, :3] = WORKPIECE   # a part 3 cells wide touching the edge: kept whole
    np.testing.assert_array_equal(open_labels(edge_part, kernel=3), edge_part)


def test_label_depth_map_puts_closed_cell_labels_on_all_points():
    # A 10 x 10 mm floor at z=0 (one point per 1 mm cell) with a 4 x 4 mm part at z=5 mm whose middle
    # point was called background; plus a point below the part and a NaN row.
    x, y = np.meshgrid(np.arange(10) * 0.001, np.arange(10) * 0.001)
    points = np.stack([x.ravel(), y.ravel(), np.zeros(100)], axis=1)
    labels = np.zeros(100, np.uint8)
    part = (x.ravel() >= 0.003) & (x.ravel() <= 0.006) & (y.ravel() >= 0.003) & (y.ravel() <= 0.006)
    points[part, 2] = 0.005
    labels[part] = WORKPIECE
    labels[4 * 10 + 4] = BACKGROUND  # the miss inside the part
    points = np.vstack([points, [[0.004, 0.004, 0.0], [np.nan, np.nan, np.nan]]])
    labels = np.append(labels, [BACKGROUND, IGNORE]).astype(np.uint8)
    result = label_depth_map(points.astype(np.float32), labels, closing_kernel=3, **MAP)
    assert result.raw_cells[4, 4] == BACKGROUND and result.cells[4, 4] == WORKPIECE
    expected = np.append(part, [True, False]).astype(np.uint8)
    expected[-1] = IGNORE  # never projected: keeps its label
    np.testing.assert_array_equal(result.point_labels, expected)
    assert result.cells.sum() == 16
    # Same grid as preprocessing would build.
    assert result.depth_map.grid == fit_grid(points, pixel_size=0.001, frame_size=64, rule="fixed")
    np.testing.assert_array_equal(result.depth_map.depth, cloud_to_depth(points, result.depth_map.grid).depth)


def test_bad_input():
    with pytest.raises(InputError, match="closing kernel must be an odd integer >= 1, got 2"):
        close_labels(np.zeros((3, 3), np.uint8), kernel=2)
    with pytest.raises(InputError, match="closing kernel must be an odd integer >= 1, got True"):
        close_labels(np.zeros((3, 3), np.uint8), kernel=True)
    with pytest.raises(InputError, match="opening kernel must be an odd integer >= 1, got 0"):
        open_labels(np.zeros((3, 3), np.uint8), kernel=0)
    with pytest.raises(InputError, match=r"cell labels must be a \(rows, cols\) array, got shape \(3,\)"):
        close_labels(np.zeros(3, np.uint8), kernel=3)
    with pytest.raises(InputError, match=r"point labels must have shape \(2,\), got \(3,\)"):
        label_depth_map(np.zeros((2, 3), np.float32), np.zeros(3, np.uint8), closing_kernel=3, **MAP)
