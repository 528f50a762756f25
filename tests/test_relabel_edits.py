"""Label-map edits (rectangle, brush, edit log) and the mapping back to points, against hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.relabel.edits import (apply_brush, apply_operations, apply_rectangle, brush_footprint,
                                  operation_footprint, relabel_points)
from binseg.types import BACKGROUND, IGNORE, WORKPIECE


def _map():
    cells = np.zeros((6, 8), np.uint8)
    cells[1:4, 2:6] = WORKPIECE
    cells[5, 7] = IGNORE
    return cells


def test_rectangle_turns_workpiece_into_background_and_back_with_the_modifier():
    cells = _map()
    out = apply_rectangle(cells, rows=(3, 2), cols=(5, 3), label=BACKGROUND)
    expected = cells.copy()
    expected[2:4, 3:6] = BACKGROUND
    np.testing.assert_array_equal(out, expected)
    assert cells[2, 3] == WORKPIECE  # input untouched
    back = apply_rectangle(out, rows=(0, 5), cols=(0, 7), label=WORKPIECE)
    expected = np.full((6, 8), WORKPIECE, np.uint8)
    expected[5, 7] = IGNORE
    np.testing.assert_array_equal(back, expected)


def test_rectangle_is_clipped_to_the_map():
    out = apply_rectangle(_map(), rows=(-5, 1), cols=(4, 100), label=BACKGROUND)
    expected = _map()
    expected[1, 4:6] = BACKGROUND
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(apply_rectangle(_map(), rows=(-9, -2), cols=(0, 3), label=BACKGROUND), _map())


def test_brush_paints_disks_but_not_ignore():
    assert [len(v) for v in brush_footprint(0)] == [1, 1]
    assert len(brush_footprint(2)[0]) == 13  # 1 + 4 + 4 + 4 cells with d_row^2 + d_col^2 <= 4
    out = apply_brush(_map(), points=np.array([[5, 6]]), radius=1, label=WORKPIECE)
    expected = _map()
    expected[4, 6] = expected[5, 5] = expected[5, 6] = WORKPIECE  # (5, 7) stays IGNORE, row 6 is off the map
    np.testing.assert_array_equal(out, expected)


def test_operation_log_replays_in_order():
    operations = [{"tool": "rectangle", "rows": [1, 3], "cols": [2, 5], "label": BACKGROUND},
                  {"tool": "brush", "points": [[2, 3], [2, 4]], "radius": 0, "label": WORKPIECE}]
    out = apply_operations(_map(), operations)
    expected = np.zeros((6, 8), np.uint8)
    expected[5, 7] = IGNORE
    expected[2, 3:5] = WORKPIECE
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(apply_operations(_map(), []), _map())


def test_footprint_covers_whole_rectangles_and_disks():
    operations = [{"tool": "rectangle", "rows": [4, 2], "cols": [0, 1], "label": BACKGROUND},
                  {"tool": "brush", "points": [[0, 7]], "radius": 1, "label": WORKPIECE}]
    expected = np.zeros((6, 8), bool)
    expected[2:5, 0:2] = True
    expected[0, 6:8] = expected[1, 7] = True
    np.testing.assert_array_equal(operation_footprint((6, 8), operations), expected)
    with pytest.raises(InputError, match="operation 0 must have a tool"):
        operation_footprint((6, 8), [3])


def test_relabel_points_changes_only_points_of_edited_cells():
    cells = np.array([[BACKGROUND, BACKGROUND], [WORKPIECE, IGNORE]], np.uint8)
    edited = np.array([[True, False], [False, True]])
    # Cell 0 (edited): a top point and a hidden lower one, both take background. Cell 1 (not edited) keeps
    # its point's own label; cell 3 is edited but IGNORE; the NaN row (-1) keeps its label.
    labels = np.array([WORKPIECE, WORKPIECE, WORKPIECE, WORKPIECE, IGNORE], np.uint8)
    cell = np.array([0, 0, 1, 3, -1])
    np.testing.assert_array_equal(relabel_points(labels, cell, cells, edited),
                                  [BACKGROUND, BACKGROUND, WORKPIECE, WORKPIECE, IGNORE])


@pytest.mark.parametrize("operations, match", [
    ("nope", "operations must be a list"),
    ([{"tool": "lasso"}], "operation 0 must have a tool from rectangle, brush, got 'lasso'"),
    ([7], "operation 0 must have a tool from rectangle, brush, got 7"),
    ([{"tool": "rectangle", "rows": [0], "cols": [0, 1], "label": 0}], "operation 0: rectangle rows must be a pair"),
    ([{"tool": "rectangle", "rows": [0, 1.5], "cols": [0, 1], "label": 0}], "rectangle rows must be a pair of integers"),
    ([{"tool": "rectangle", "rows": [0, 1], "cols": [0, 1], "label": 255}], "label must be 0 .background. or 1"),
    ([{"tool": "rectangle", "rows": [0, 1], "cols": [0, 1], "label": True}], "label must be 0"),
    ([{"tool": "brush", "points": "x", "radius": 1, "label": 0}], "brush points must be a list"),
    ([{"tool": "brush", "points": [], "radius": 1, "label": 0}], "brush points must be a list of 1..100000"),
    ([{"tool": "brush", "points": [[1, "a"]], "radius": 1, "label": 0}], "a brush point must be a pair of integers"),
    ([{"tool": "brush", "points": [[1, 1]], "radius": 1000, "label": 0}], "brush radius must be an integer"),
    ([{"tool": "brush", "points": [[1, 1]], "radius": 1.5, "label": 0}], "brush radius must be an integer"),
])
def test_bad_operations(operations, match):
    with pytest.raises(InputError, match=match):
        apply_operations(_map(), operations)


def test_bad_maps():
    with pytest.raises(InputError, match="label map must be a .rows, cols. uint8 array, got float64"):
        apply_rectangle(np.zeros((2, 2)), rows=(0, 1), cols=(0, 1), label=0)
    with pytest.raises(InputError, match="edited cells shape .1, 2. does not match the map shape .2, 2."):
        relabel_points(np.zeros(1, np.uint8), np.zeros(1, int), np.zeros((2, 2), np.uint8), np.zeros((1, 2), bool))
    with pytest.raises(InputError, match="point labels shape .2,. does not match .1,."):
        relabel_points(np.zeros(2, np.uint8), np.zeros(1, int), np.zeros((2, 2), np.uint8), np.zeros((2, 2), bool))


def test_brush_cells_both_ways_equal_the_disks_by_brute_force():
    from binseg.relabel.edits import brush_cells

    rng = np.random.default_rng(4)
    ways = set()
    for _ in range(150):
        shape = tuple(int(v) for v in rng.integers(1, 25, 2))
        radius, count = int(rng.integers(0, 7)), int(rng.integers(1, 40))
        points = rng.integers(-10, 35, (count, 2))
        expected = np.zeros(shape, bool)
        for row, col in points:
            for r in range(shape[0]):
                for c in range(shape[1]):
                    expected[r, c] |= (r - row) ** 2 + (c - col) ** 2 <= radius ** 2
        d_row, _ = brush_footprint(radius)
        ways.add(count * len(d_row) <= (shape[0] + 2 * radius) * (shape[1] + 2 * radius))
        np.testing.assert_array_equal(brush_cells(shape, points, radius), expected)
    assert ways == {True, False}  # both the stamping and the distance-transform way were checked


def test_a_huge_brush_within_the_limits_costs_little_memory():
    import tracemalloc

    from binseg.relabel.edits import MAX_BRUSH_RADIUS, MAX_STROKE_POINTS

    # The stroke the hardening review sent: 100,000 points of radius 100 asked the old per-point stamping
    # for 100,000 x 31,417 cells (23 GB); the distance transform needs a few padded maps.
    points = np.random.default_rng(0).integers(0, (200, 300), (MAX_STROKE_POINTS, 2))
    tracemalloc.start()
    out = apply_brush(np.zeros((200, 300), np.uint8), points=points, radius=MAX_BRUSH_RADIUS, label=WORKPIECE)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert out.all() and peak < 50e6


def test_edit_logs_over_the_budget_are_refused_before_any_work():
    from binseg.relabel.edits import MAX_EDIT_WORK, MAX_OPERATIONS, EditTooLarge, edit_work

    rectangle = {"tool": "rectangle", "rows": [0, 1], "cols": [0, 1], "label": 0}
    with pytest.raises(EditTooLarge, match=f"operations must be at most {MAX_OPERATIONS} in one save, got"):
        apply_operations(_map(), [rectangle] * (MAX_OPERATIONS + 1))
    # By hand on a 6 x 8 map: a rectangle costs one map copy (48); a 2-point brush of radius 1 a copy plus
    # 2 x 5 stamped cells (less than the 8 x 10 padded map).
    brush = {"tool": "brush", "points": np.array([[1, 1], [2, 2]]), "radius": 1, "label": 1}
    assert edit_work((6, 8), [rectangle, brush]) == 48 + 48 + 10
    side = int(np.sqrt(MAX_EDIT_WORK / 1000)) + 1  # a map on which 1,000 rectangles exceed the budget
    with pytest.raises(EditTooLarge, match=r"must cost at most 50,000,000 cell visits in one save, got"):
        apply_operations(np.zeros((side, side), np.uint8), [rectangle] * 1000)
    assert isinstance(EditTooLarge("x"), InputError)
