"""Equation 2 (label_by_difference) against hand-computed cases, a brute-force rule and toy scenes."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.autolabel import (build_reference, check_alignment, label_by_difference, merge_clouds,
                              remove_isolated, smooth_heights, unreferenced_fraction, xy_overlap)
from binseg.autolabel.dataset import label_agreement
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, IGNORE, WORKPIECE

TOY = dict(bin_size=(0.06, 0.05), part_size=(0.02, 0.012), num_parts=2, spacing=0.001, dropout=0.1)


def _brute_force(filled, empty, cell_size, d_max, origin, neighbours=False):
    """The rule written out point by point, with cells computed independently of Grid."""
    def cell(p):
        return np.floor((p[:2] - origin) / cell_size + 0.5).astype(int)
    labels = []
    for p in filled:
        if not np.isfinite(p).all():
            labels.append(IGNORE)
            continue
        reach = 1 if neighbours else 0
        near = [q for q in empty if np.abs(cell(q) - cell(p)).max() <= reach and np.linalg.norm(q - p) <= d_max]
        labels.append(BACKGROUND if near else WORKPIECE)
    return np.array(labels, dtype=np.uint8)


def test_identical_scan_has_no_workpiece():
    empty = make_toy_scene(seed=3, **{**TOY, "num_parts": 0}).points
    reference = build_reference([empty], cell_size=0.002)
    labels = label_by_difference(empty, reference, d_max=0.002)
    assert (labels == BACKGROUND).all()


def test_part_in_bin_gets_exactly_its_points():
    filled = make_toy_scene(seed=3, **TOY)
    # Two empty scans of the same bin with independent dropouts, merged as the paper records several.
    empties = [make_toy_scene(seed=s, **{**TOY, "num_parts": 0}).points for s in (3, 4)]
    reference = build_reference(empties, cell_size=0.002)
    labels = label_by_difference(filled.points, reference, d_max=0.003, check_neighbours=True)
    assert (filled.labels == WORKPIECE).sum() > 100
    np.testing.assert_array_equal(labels, filled.labels)
    # With its own cell only, the rule misses a few floor points at the foot of the 15 cm wall (their
    # cell's empty points all lie on the wall top): the discretization error check_neighbours removes.
    own_cell = label_by_difference(filled.points, reference, d_max=0.003)
    wrong = filled.points[own_cell != filled.labels]
    assert 0 < len(wrong) <= 5
    wall_distance = np.minimum(0.03 - 0.01 - np.abs(wrong[:, 0]), 0.025 - 0.01 - np.abs(wrong[:, 1]))
    assert (np.abs(wall_distance) < 0.002).all()


# d_max <= s_gc with neighbours takes the one-query path, d_max > s_gc the nine-query one.
@pytest.mark.parametrize("neighbours, cell_size, d_max", [(False, 0.003, 0.002), (True, 0.003, 0.002),
                                                          (False, 0.002, 0.003), (True, 0.002, 0.003)])
def test_matches_brute_force(rng, neighbours, cell_size, d_max):
    empty = np.c_[rng.uniform(0, 0.02, (300, 2)), rng.normal(0, 0.001, 300)]
    filled = np.c_[rng.uniform(-0.002, 0.022, (200, 2)), rng.normal(0, 0.003, 200)]
    filled[5] = np.nan
    reference = build_reference([empty], cell_size=cell_size)
    labels = label_by_difference(filled, reference, d_max=d_max, check_neighbours=neighbours)
    origin = np.array(reference.grid.origin_xy)
    expected = _brute_force(filled, empty, cell_size, d_max, origin, neighbours)
    np.testing.assert_array_equal(labels, expected)
    assert labels[5] == IGNORE and (labels == BACKGROUND).sum() > 20 and (labels == WORKPIECE).sum() > 20


def test_neighbouring_cells_fix_a_border_point():
    # The reference's XY minimum is (0, 0), so cells of 2 mm are centred on multiples of 2 mm. The
    # filled point at x = 0.9 mm lies in the cell of x = 0, the empty point at x = 1.1 mm in the next.
    reference = build_reference([np.array([[0.0011, 0.0, 0.0], [0.0, 0.02, 0.0]])], cell_size=0.002)
    point = np.array([[0.0009, 0.0, 0.0]])
    assert label_by_difference(point, reference, d_max=0.001).tolist() == [WORKPIECE]
    assert label_by_difference(point, reference, d_max=0.001, check_neighbours=True).tolist() == [BACKGROUND]


def test_distance_is_euclidean():
    reference = build_reference([np.zeros((1, 3))], cell_size=0.01)
    points = np.array([[0.003, 0.0, 0.0039], [0.003, 0.0, 0.0041]])  # 4.94 mm and 5.06 mm away
    assert label_by_difference(points, reference, d_max=0.005).tolist() == [BACKGROUND, WORKPIECE]


def test_points_outside_the_reference_are_workpiece():
    reference = build_reference([np.zeros((1, 3))], cell_size=0.002)
    points = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    assert label_by_difference(points, reference, d_max=0.002).tolist() == [WORKPIECE, BACKGROUND]
    assert unreferenced_fraction(points, reference) == 0.5


def test_smooth_heights_is_a_per_cell_median_on_world_aligned_cells():
    # Cells of 1 mm centred on multiples of 1 mm: the first three points share the cell of x = 0.
    points = np.array([[-0.0004, 0, 0.0], [0.0001, 0, 0.004], [0.0004, 0, 0.001],
                       [0.0011, 0, 0.009], [np.nan, 0, 0]], np.float32)
    out = smooth_heights(points, cell_size=0.001)
    np.testing.assert_allclose(out[:4, 2], [0.001, 0.001, 0.001, 0.009])
    np.testing.assert_array_equal(out[:4, :2], points[:4, :2])
    assert np.isnan(out[4, 0]) and points[0, 2] == 0.0  # NaN rows stay NaN; input untouched
    assert np.isnan(smooth_heights(np.full((2, 3), np.nan), cell_size=0.001)).all()


def test_smoothing_the_reference_recovers_thin_parts_under_sensor_noise():
    # 4 mm plates, 1 mm height noise in the filled and the empty scans: point by point, a plate point
    # often lies within d_max of one of the many noisy empty points around it; a reference smoothed to
    # its cell medians leaves only the filled point's own noise.
    scene = dict(bin_size=(0.12, 0.1), part_size=(0.04, 0.03), num_parts=2, spacing=0.001, dropout=0.05,
                 noise_std=0.001)
    filled = make_toy_scene(seed=5, **scene)
    empties = [make_toy_scene(seed=s, **{**scene, "num_parts": 0}).points for s in (6, 7)]
    raw = label_by_difference(filled.points, build_reference(empties, cell_size=0.003), d_max=0.0025,
                              check_neighbours=True)
    smoothed = label_by_difference(filled.points, build_reference(empties, cell_size=0.003, smoothing=0.003),
                                   d_max=0.0025, check_neighbours=True)
    raw_iou = label_agreement(raw, filled.labels)["mean_iou"]
    smoothed_iou = label_agreement(smoothed, filled.labels)["mean_iou"]
    assert raw_iou < 0.75 and smoothed_iou > 0.9, (raw_iou, smoothed_iou)


def test_remove_isolated_turns_flying_pixels_into_background(rng):
    # A 10 x 10 plate of workpiece points 1 mm apart, two lone workpiece points (a flying pixel 20 mm above
    # the plate, one beside it) and a background point next to the plate.
    x, y = np.meshgrid(np.arange(10) * 0.001, np.arange(10) * 0.001)
    plate = np.c_[x.ravel(), y.ravel(), np.full(100, 0.004)]
    points = np.vstack([plate, [[0.005, 0.005, 0.024], [0.03, 0.0, 0.004], [0.011, 0.0, 0.0], [np.nan] * 3]])
    labels = np.r_[np.ones(100), [WORKPIECE, WORKPIECE, BACKGROUND, IGNORE]].astype(np.uint8)
    out = remove_isolated(points, labels, radius=0.005, min_neighbours=3)
    np.testing.assert_array_equal(out, np.r_[np.ones(100), [BACKGROUND, BACKGROUND, BACKGROUND, IGNORE]])
    # A plate corner has 3 neighbours within 1.5 mm: kept with 3, removed when 4 are needed.
    corners = remove_isolated(points, labels, radius=0.0015, min_neighbours=4)[:100].reshape(10, 10)
    assert corners[0, 0] == BACKGROUND and corners[0, 1] == WORKPIECE and corners.sum() == 96
    np.testing.assert_array_equal(remove_isolated(points, labels, radius=0.005, min_neighbours=0), labels)
    none = remove_isolated(points, np.zeros(len(points), np.uint8), radius=0.005, min_neighbours=3)
    assert not none.any()
    with pytest.raises(InputError, match="min neighbours must be a non-negative integer, got 1.5"):
        remove_isolated(points, labels, radius=0.005, min_neighbours=1.5)
    with pytest.raises(InputError, match=r"labels must have shape \(104,\), got \(3,\)"):
        remove_isolated(points, labels[:3], radius=0.005, min_neighbours=3)


def test_merge_drops_nan_and_counts_scans():
    reference = build_reference([np.zeros((2, 3)), np.array([[np.nan, 0, 0], [0.001, 0, 0]])], cell_size=0.002)
    assert reference.num_points == 3 and reference.num_scans == 2


def test_xy_overlap():
    box = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert xy_overlap(box, box) == 1.0
    assert xy_overlap(box + [0.5, 0.0, 0.0], box) == pytest.approx(0.5)
    assert xy_overlap(box + [2.0, 0.0, 0.0], box) == 0.0


def test_alignment_accepts_a_real_scene_and_rejects_shifted_or_flipped_ones():
    filled = make_toy_scene(seed=3, **TOY).points
    empty = make_toy_scene(seed=4, **{**TOY, "num_parts": 0}).points
    reference = build_reference([empty], cell_size=0.002)
    check_alignment("ok.ply", filled, label_by_difference(filled, reference, d_max=0.003), reference)
    shifted = filled + np.array([0.05, 0.0, 0.0], np.float32)
    with pytest.raises(InputError, match="shifted.ply must overlap the empty-bin scans in XY, got 18%"):
        check_alignment("shifted.ply", shifted, label_by_difference(shifted, reference, d_max=0.003), reference)
    flipped = filled * np.array([1, 1, -1], np.float32) - np.array([0, 0, 0.5], np.float32)
    with pytest.raises(InputError, match="flipped.ply must match the empty bin somewhere .* got only 0.00%"):
        check_alignment("flipped.ply", flipped, label_by_difference(flipped, reference, d_max=0.003), reference)
    with pytest.raises(InputError, match="nan.ply must hold finite points"):
        check_alignment("nan.ply", np.full((2, 3), np.nan), np.full(2, IGNORE, np.uint8), reference)


def test_bad_input():
    with pytest.raises(InputError, match="empty-bin scans must be at least one, got none"):
        build_reference([], cell_size=0.002)
    with pytest.raises(InputError, match="empty-bin scans must hold finite points"):
        merge_clouds([np.full((3, 3), np.nan)])
    with pytest.raises(InputError, match=r"empty scan 0 must have shape \(N, 3\), got \(4, 2\)"):
        build_reference([np.zeros((4, 2))], cell_size=0.002)
    with pytest.raises(InputError, match="empty scan 0 must be numeric"):
        build_reference([np.array([["a", "b", "c"]])], cell_size=0.002)
    with pytest.raises(InputError, match="cell size s_gc must be a positive length of at most 100 mm"):
        build_reference([np.zeros((1, 3))], cell_size=0.0)
    with pytest.raises(InputError, match="cell size s_gc must be a positive length"):
        build_reference([np.zeros((1, 3))], cell_size=0.5)
    with pytest.raises(InputError, match="smoothing cell size must be a positive length"):
        build_reference([np.zeros((1, 3))], cell_size=0.002, smoothing=-0.001)
    with pytest.raises(InputError, match="makes .* cells"):
        build_reference([np.array([[0, 0, 0], [100.0, 100.0, 0]])], cell_size=0.001)
    reference = build_reference([np.zeros((1, 3))], cell_size=0.002)
    with pytest.raises(InputError, match="d_max must be a positive length"):
        label_by_difference(np.zeros((1, 3)), reference, d_max=-1.0)
    with pytest.raises(InputError, match="d_max must be a positive length"):
        label_by_difference(np.zeros((1, 3)), reference, d_max=float("nan"))
    with pytest.raises(InputError, match=r"filled points must have shape \(N, 3\)"):
        label_by_difference(np.zeros((3,)), reference, d_max=0.002)
    with pytest.raises(TypeError, match="reference must be an EmptyReference, got ndarray"):
        label_by_difference(np.zeros((1, 3)), np.zeros((1, 3)), d_max=0.002)
    assert unreferenced_fraction(np.full((2, 3), np.nan), reference) == 0.0


def test_simulated_bin_empty_and_one_part():
    """The simulator's empty-bin scan and a scan of the same bin with one part (noise-free): the empty
    scan against itself has no workpiece point, and the part gets exactly its points."""
    pytest.importorskip("pybullet")
    pytest.importorskip("open3d")
    from binseg.simulation import simulate_empty_scan, simulate_scene

    empty = simulate_empty_scan(bin="euro_eighth", noise="ideal", seed=1, resolution=192).points.reshape(-1, 3)
    scan = simulate_scene(bin="euro_eighth", workpiece="flange", num_parts=1, noise="ideal", seed=2,
                          resolution=192, scans_per_scene=1)[0]
    reference = build_reference([empty], cell_size=0.003)
    identical = label_by_difference(empty, reference, d_max=0.002, check_neighbours=True)
    assert not (identical == WORKPIECE).any() and (identical == BACKGROUND).sum() > 20_000
    labels = label_by_difference(scan.points.reshape(-1, 3), reference, d_max=0.002, check_neighbours=True)
    truth = scan.labels.reshape(-1)
    assert (truth == WORKPIECE).sum() > 100
    np.testing.assert_array_equal(labels, truth)
