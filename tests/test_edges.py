"""Stage 5 at the mask's edges (binseg.projection.edges): points of edge cells take the label of the cells
nearest them in height and place; every other point keeps its cell's label."""

import json

import numpy as np
import pytest

from binseg.projection import cloud_to_depth, labels_to_cells, mask_to_labels
from binseg.projection.edges import edge_cells, refine_edge_labels
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, WORKPIECE, Grid

PIXEL = 0.01


def _row_of_cells(points, mask):
    """A 1 x len(mask) grid of 1 cm cells centred at x = 0, 1, 2... cm, its depth map, and the plain labels."""
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=PIXEL, shape=(1, len(mask)))
    points = np.asarray(points, np.float32)
    depth_map = cloud_to_depth(points, grid)
    mask = np.asarray(mask, dtype=bool)[None, :]
    return depth_map, mask, mask_to_labels(mask, depth_map)


def test_a_floor_point_in_a_part_cell_goes_to_the_floor_and_the_part_stays():
    # Cell 0: floor (z 0). Cells 1 and 2: a 1 cm high part, whose cell 1 also caught a floor point at x 7 mm.
    # By hand, for that floor point (exponents d_xy^2 / 2 (1.5 cm)^2 + dz^2 / 2 (3 mm)^2):
    #   cell 0 (x 0, z 0): 0.109; cell 1 (x 1 cm, z 1 cm): 0.020 + 5.556; cell 2: 0.376 + 5.556
    #   workpiece share = (e^-5.576 + e^-5.932) / (e^-0.109 + e^-5.576 + e^-5.932) = 0.007 -> background.
    # The part's point at x 6 mm, z 1 cm: cell 0 5.636, cell 1 0.036, cell 2 0.436 -> share 0.998, workpiece.
    points = [[0.0, 0.0, 0.0], [0.007, 0.0, 0.0], [0.006, 0.0, 0.01], [0.012, 0.0, 0.01], [0.02, 0.0, 0.01]]
    depth_map, mask, plain = _row_of_cells(points, [False, True, True])
    assert plain.tolist() == [BACKGROUND, WORKPIECE, WORKPIECE, WORKPIECE, WORKPIECE]
    refined = refine_edge_labels(plain, mask, depth_map, depth_map.depth, np.asarray(points))
    assert refined.tolist() == [BACKGROUND, BACKGROUND, WORKPIECE, WORKPIECE, WORKPIECE]
    assert plain.tolist()[1] == WORKPIECE  # the input is not changed in place


def test_a_part_point_in_a_cell_called_floor_joins_the_part():
    # 3 x 3 cells of 1 cm: the part covers the right column (z 1 cm) and reaches into the middle cell, whose
    # highest point is the part's (x 14 mm, y 10 mm) beside a floor point (x 8 mm); the mask calls the middle
    # cell background. By hand, for the part point: its own cell 0.036 (background); the right column
    # 0.302, 0.080, 0.302 (workpiece); every floor cell more than 5.5 -> share (2 e^-0.302 + e^-0.080) /
    # (that + e^-0.036) = 0.71, workpiece. The floor point: the floor cell left of it 0.142 -> background.
    points = [[0.01 * c, 0.01 * r, 0.01 if c == 2 else 0.0] for r in range(3) for c in range(3) if (r, c) != (1, 1)]
    points += [[0.014, 0.01, 0.01], [0.008, 0.01, 0.0]]
    grid = Grid(origin_xy=(0.0, 0.0), pixel_size=PIXEL, shape=(3, 3))
    points = np.asarray(points, np.float32)
    depth_map = cloud_to_depth(points, grid)
    mask = np.zeros((3, 3), dtype=bool)
    mask[:, 2] = True
    plain = mask_to_labels(mask, depth_map)
    refined = refine_edge_labels(plain, mask, depth_map, depth_map.depth, points)
    assert plain[-2:].tolist() == [BACKGROUND, BACKGROUND]
    assert refined[-2:].tolist() == [WORKPIECE, BACKGROUND]
    assert refined[:-2].tolist() == plain[:-2].tolist()


def test_only_edge_cells_change():
    # Cell 0 lies two cells from the part: not an edge, so its odd point (as high as the part) keeps its label.
    points = [[0.0, 0.0, 0.01], [0.01, 0.0, 0.0], [0.02, 0.0, 0.01], [0.03, 0.0, 0.01]]
    depth_map, mask, plain = _row_of_cells(points, [False, False, True, True])
    assert edge_cells(mask).tolist() == [[False, True, True, False]]
    refined = refine_edge_labels(plain, mask, depth_map, depth_map.depth, np.asarray(points))
    assert refined.tolist() == plain.tolist() == [BACKGROUND, BACKGROUND, WORKPIECE, WORKPIECE]


def test_undecided_cells_lend_no_weight_and_keep_their_points():
    # Cell 0 was cropped out of the frame (undecided, background): the floor point in cell 1 has only part
    # cells to follow, and cell 0's point stays as it was.
    points = [[0.0, 0.0, 0.0], [0.007, 0.0, 0.0], [0.012, 0.0, 0.01], [0.02, 0.0, 0.01]]
    depth_map, mask, plain = _row_of_cells(points, [False, True, True])
    decided = np.array([[False, True, True]])
    assert not edge_cells(mask, decided).any()
    refined = refine_edge_labels(plain, mask, depth_map, depth_map.depth, np.asarray(points), decided=decided)
    assert refined.tolist() == plain.tolist()


def test_points_not_projected_keep_their_label():
    points = np.array([[0.0, 0.0, 0.0], [0.007, 0.0, 0.0], [np.nan, np.nan, np.nan], [0.5, 0.0, 0.0],
                       [0.012, 0.0, 0.01]], np.float32)
    depth_map, mask, plain = _row_of_cells(points, [False, True])
    refined = refine_edge_labels(plain, mask, depth_map, depth_map.depth, points)
    assert refined[2] == refined[3] == BACKGROUND and refined[1] == BACKGROUND and refined[4] == WORKPIECE


def test_with_the_true_mask_the_refined_points_have_fewer_errors_on_a_toy_bin():
    # Rotated plates 4 mm thick on a floor, 1 mm point spacing, 4 mm cells: each plate's edge cells hold floor
    # points that the plain back-projection calls workpiece. Given the exact cell mask (each cell its highest
    # point's label), the refined labels must get most of them right and break none elsewhere.
    cloud = make_toy_scene(seed=3, num_parts=8, spacing=0.001, dropout=0.0)
    grid = Grid(origin_xy=(-0.2, -0.15), pixel_size=0.004, shape=(76, 101))
    depth_map = cloud_to_depth(cloud.points, grid)
    mask = labels_to_cells(cloud.labels, depth_map) == WORKPIECE
    heights = np.where(np.isfinite(depth_map.depth), depth_map.depth, 0.0)
    plain = mask_to_labels(mask, depth_map)
    refined = refine_edge_labels(plain, mask, depth_map, heights, cloud.points)
    projected = depth_map.point_cell >= 0
    plain_errors = int(((plain != cloud.labels) & projected).sum())
    refined_errors = int(((refined != cloud.labels) & projected).sum())
    assert plain_errors > 200
    assert refined_errors < 0.2 * plain_errors, (plain_errors, refined_errors)
    changed = refined != plain
    assert edge_cells(mask).ravel()[depth_map.point_cell[changed]].all()


def test_segment_cloud_refines_the_edges_of_an_exact_network_and_keeps_the_crop_background():
    # An oracle network (its logits are the true frame labels) on the toy bin at 4 mm pixels, in a frame of
    # 64 pixels that crops the 101 x 76 grid: refining its edges must leave fewer wrong points, change points
    # of edge cells only, and leave every point cropped out of the frame background.
    from binseg.config import PreprocessConfig
    from binseg.pipeline import preprocess, segment_cloud

    cloud = make_toy_scene(seed=3, num_parts=8, spacing=0.001, dropout=0.0)
    config = PreprocessConfig(pixel_size=0.004, pixel_size_rule="fixed", frame_size=64, fill_kernel=3)
    truth_frame = preprocess(cloud, config).frame_labels

    def oracle(batch):
        return np.stack([truth_frame != WORKPIECE, truth_frame == WORKPIECE]).astype(np.float32)[None]

    plain = segment_cloud(cloud, oracle, config, refine_edges=False)
    refined = segment_cloud(cloud, oracle, config)
    assert np.array_equal(plain.cell_mask, refined.cell_mask)
    projected = plain.prepared.depth_map.point_cell >= 0
    in_frame = np.zeros(len(cloud.points), dtype=bool)
    framing = plain.prepared.framing
    decided = framing.from_frame(np.ones((64, 64), dtype=bool), fill_value=False).ravel()
    assert np.array_equal(decided, framing.cells_in_frame().ravel())
    in_frame[projected] = decided[plain.prepared.depth_map.point_cell[projected]]
    plain_errors = int(((plain.labels != cloud.labels) & in_frame).sum())
    refined_errors = int(((refined.labels != cloud.labels) & in_frame).sum())
    assert refined_errors < 0.2 * plain_errors, (plain_errors, refined_errors)
    assert (cloud.labels[~in_frame] == WORKPIECE).any() and (refined.labels[~in_frame] == BACKGROUND).all()
    changed = refined.labels != plain.labels
    assert changed.any() and edge_cells(plain.cell_mask).ravel()[plain.prepared.depth_map.point_cell[changed]].all()


def test_segment_command_reports_the_rule_and_no_refine_edges_gives_the_paper_labels(tmp_path):
    # The shipped model on a toy bin, through `binseg segment`: the report says which rule labelled the points,
    # and --no-refine-edges gives every point its pixel's label (the labels then follow the mask exactly).
    pytest.importorskip("torch")
    from binseg.cli import main
    from binseg.segment import Segmenter

    cloud = make_toy_scene(seed=5, num_parts=6, spacing=0.001, dropout=0.0)
    npy = tmp_path / "scan.npy"
    np.save(npy, cloud.points)
    written = {}
    for flag in ([], ["--no-refine-edges"]):
        out = tmp_path / ("plain" if flag else "refined")
        assert main(["segment", str(npy), "--out", str(out), "--no-localize", *flag]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["model"]["refine_edges"] is (not flag)
        written[bool(flag)] = np.load(out / "labels.npy")
    result = Segmenter.load(None, localize=False, refine_edges=False).segment(cloud.points)
    assert np.array_equal(written[True], mask_to_labels(result.cell_mask, result.prepared.depth_map))
    assert not np.array_equal(written[True], written[False])
