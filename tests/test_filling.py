"""Stage 2: blur-k hole filling, checked against values computed by hand."""

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.filling import fill_holes
from binseg.types import BACKGROUND, IGNORE, WORKPIECE


def _six_by_six():
    depth = np.tile(np.arange(6, dtype=np.float32), (6, 1))  # depth[r, c] = c
    for cell in [(0, 0), (0, 1), (1, 0), (1, 1), (3, 4)]:
        depth[cell] = np.nan
    return depth


def test_six_by_six_by_hand():
    depth = _six_by_six()
    filled, _ = fill_holes(depth, kernel=3)
    # Iteration 1 (valid neighbours only):
    #   (0,1): (0,2)=2, (1,2)=2                        -> 2.0
    #   (1,0): (2,0)=0, (2,1)=1                        -> 0.5
    #   (1,1): (0,2)=2, (1,2)=2, (2,0)=0, (2,1)=1, (2,2)=2 -> 7/5 = 1.4
    #   (3,4): three 3s, two 4s, three 5s              -> 32/8 = 4.0
    #   (0,0): no valid neighbour yet, waits
    # Iteration 2: (0,0): (0,1)=2.0, (1,0)=0.5, (1,1)=1.4 -> 3.9/3 = 1.3
    assert filled[0, 1] == pytest.approx(2.0)
    assert filled[1, 0] == pytest.approx(0.5)
    assert filled[1, 1] == pytest.approx(1.4)
    assert filled[3, 4] == pytest.approx(4.0)
    assert filled[0, 0] == pytest.approx(1.3)
    valid = np.isfinite(depth)
    assert np.array_equal(filled[valid], depth[valid])  # fill never changes measured cells
    assert np.isfinite(filled).all()


def test_larger_kernel_reaches_further():
    depth = _six_by_six()
    filled, _ = fill_holes(depth, kernel=5)
    # With k = 5, (0,0) sees (0,2)=2, (1,2)=2, (2,0)=0, (2,1)=1, (2,2)=2 in the first iteration -> 1.4.
    assert filled[0, 0] == pytest.approx(1.4)


def test_label_majority_vote_and_tie_goes_to_background():
    depth = np.ones((3, 3), np.float32)
    depth[1, 1] = np.nan
    labels = np.array([[1, 1, 1], [1, 0, 0], [0, 0, 0]], np.uint8)  # 4 workpiece vs 4 background
    _, voted = fill_holes(depth, kernel=3, labels=labels)
    assert voted[1, 1] == BACKGROUND
    labels[2, 0] = WORKPIECE  # 5 vs 3
    _, voted = fill_holes(depth, kernel=3, labels=labels)
    assert voted[1, 1] == WORKPIECE
    labels[:] = IGNORE  # nobody votes
    _, voted = fill_holes(depth, kernel=3, labels=labels)
    assert voted[1, 1] == IGNORE


def test_filled_labels_vote_in_later_iterations():
    depth = np.array([[1, np.nan, np.nan, np.nan]], np.float32)
    labels = np.array([[WORKPIECE, 0, 0, 0]], np.uint8)
    filled, voted = fill_holes(depth, kernel=3, labels=labels)
    assert filled.tolist() == [[1, 1, 1, 1]]
    assert voted.tolist() == [[WORKPIECE] * 4]


def test_inputs_untouched_and_no_holes_is_identity():
    depth = _six_by_six()
    before = depth.copy()
    fill_holes(depth, kernel=3, labels=np.zeros((6, 6), np.uint8))
    assert np.array_equal(before, depth, equal_nan=True)
    full = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert np.array_equal(fill_holes(full, kernel=3)[0], full)


def test_bad_input():
    with pytest.raises(InputError, match="no valid cell"):
        fill_holes(np.full((4, 4), np.nan, np.float32))
    with pytest.raises(InputError, match="odd integer"):
        fill_holes(np.ones((4, 4), np.float32), kernel=4)
    with pytest.raises(InputError, match="labels shape"):
        fill_holes(np.ones((4, 4), np.float32), labels=np.zeros((3, 3), np.uint8))
    with pytest.raises(InputError, match=r"\(rows, cols\) array"):
        fill_holes(np.ones(4, np.float32))


def test_spikes_become_holes_and_anything_two_cells_wide_stays():
    from binseg.filling import remove_spikes

    depth = np.full((12, 12), 0.10, np.float32)
    depth[2, 2] = 3.0            # a flying pixel 2.9 m above the floor
    depth[9, 2] = -1.0           # a reflection below it
    depth[5:7, 8] = 0.30         # a part two cells wide, 20 cm tall: kept
    depth[0, 11] = 0.13          # 3 cm above its neighbours: under the 5 cm threshold, kept
    depth[8:12, 7:12] = np.nan   # a hole; one lone cell inside it (its nearest valid cell is 4 cells away)
    depth[11, 11] = 0.10
    out = remove_spikes(depth, height=0.05)
    removed = np.isnan(out) & ~np.isnan(depth)
    assert sorted(zip(*np.nonzero(removed))) == [(2, 2), (9, 2), (11, 11)]
    assert np.array_equal(out[~removed], depth[~removed], equal_nan=True)
    assert depth[2, 2] == 3.0  # the input is not modified
    filled, _ = fill_holes(out, kernel=3)
    assert abs(float(filled[2, 2]) - 0.10) < 1e-6  # the spike's cell takes the floor's height


def test_spikes_equal_a_brute_force_window_scan():
    from binseg.filling import remove_spikes

    rng = np.random.default_rng(4)
    depth = rng.normal(0.1, 0.03, (23, 31)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = np.nan
    depth[rng.random(depth.shape) < 0.03] = 0.5  # strays, some at the border
    out = remove_spikes(depth, height=0.05)
    expected = depth.copy()
    for r, c in zip(*np.nonzero(np.isfinite(depth))):
        window = depth[max(r - 3, 0):r + 4, max(c - 3, 0):c + 4].copy()
        window[min(r, 3), min(c, 3)] = np.nan  # the cell itself
        others = window[np.isfinite(window)]
        if others.size == 0 or depth[r, c] > others.max() + 0.05 or depth[r, c] < others.min() - 0.05:
            expected[r, c] = np.nan
    np.testing.assert_array_equal(out, expected)
