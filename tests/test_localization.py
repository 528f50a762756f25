"""Bin localization on procedural scenes with exactly known geometry (binseg.localization.scenes)."""

import json

import cv2
import numpy as np
import pytest

from binseg._checks import InputError
from binseg.localization import (BinDetection, Cell, detect_bin, draw_detection, interior_mask, read_cell,
                                 robust_extent, write_cell)
from binseg.localization.scenes import ToteScene, bin_truth, make_tote_scene, outline_distance, plane_errors
from binseg.types import Grid

TOTE = ToteScene(inner_half_xy=(0.25, 0.17), depth=0.18, draft_deg=10.0, corner_radius=0.03,
                 floor_tilt_deg=(1.5, -2.0), yaw_deg=12.0, centre_xy=(0.05, -0.03), num_parts=6,
                 camera_offset_xy=(0.1, 0.05), spacing=0.003, hole_fraction=0.01, seed=3)


@pytest.fixture(scope="module")
def tote_points():
    return make_tote_scene(TOTE)


@pytest.fixture(scope="module")
def tote_detection(tote_points):
    return detect_bin(tote_points)


def _check_against_truth(detection, scene):
    truth = bin_truth(scene)
    rim = np.asarray(truth["inner_rim_polygon_xy"])
    angle, height = plane_errors(detection.floor_plane, np.asarray(truth["floor_plane"]), rim)
    assert detection.kind == "bin"
    assert angle < 1.0 and height < 0.005
    assert outline_distance(detection.inner_polygon_xy, rim) < 0.01


def test_tote_floor_plane_and_outline_match_the_truth(tote_detection):
    _check_against_truth(tote_detection, TOTE)
    assert abs(tote_detection.rim_z - tote_detection.floor_z - TOTE.depth) < 0.01
    assert tote_detection.support_plane is not None  # the table is in view
    # The roi is the outline's bounds plus the 2 cm margin.
    low, high = tote_detection.inner_polygon_xy.min(axis=0), tote_detection.inner_polygon_xy.max(axis=0)
    assert np.allclose(tote_detection.roi, [low[0] - 0.02, high[0] + 0.02, low[1] - 0.02, high[1] + 0.02])


@pytest.mark.parametrize("scene", [
    ToteScene(draft_deg=0.0, corner_radius=0.0, num_parts=0, spacing=0.003, seed=1),                 # a plain box
    ToteScene(draft_deg=18.0, depth=0.3, neighbour=(0.12, 0.15, 0.3), spacing=0.003, seed=2),         # a neighbour
], ids=["vertical-walls", "sloped-with-neighbour"])
def test_other_totes(scene):
    _check_against_truth(detect_bin(make_tote_scene(scene)), scene)


@pytest.mark.parametrize("seed", [0, 2])
def test_returns_far_below_the_floor_in_wall_cells_leave_the_bin_a_bin(seed):
    """A long-range sensor returns the room's floor 0.7 m below the table, and flying pixels between it and the bin
    land in the cells over the drafted walls (here one per 2 mm of the rim, 0.5-3 cm inside it, 5-70 cm below the
    floor). Those cells' highest points are on the wall; their means lie below the floor. The bin is found, within
    the benchmark's thresholds; detection version 7 counted those cells below the floor and reported a flat surface."""
    from binseg.localization.scenes import _densify

    scene = ToteScene(seed=seed, num_parts=4)
    rng = np.random.default_rng(seed)
    rim = _densify(scene.rim_polygon(), 0.002)
    inward = np.asarray(scene.centre_xy) - rim
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    flying = np.column_stack([rim + inward * rng.uniform(0.005, 0.03, (len(rim), 1)),
                              rng.uniform(-0.7, -0.05, len(rim))])
    detection = detect_bin(np.concatenate([make_tote_scene(scene), flying]))
    _check_against_truth(detection, scene)


def test_one_percent_outliers_up_to_20_m_do_not_change_the_detection(tote_detection):
    noisy = make_tote_scene(ToteScene(**{**TOTE.__dict__, "stray_fraction": 0.01, "stray_range": 20.0}))
    detection = detect_bin(noisy)
    assert outline_distance(detection.inner_polygon_xy, tote_detection.inner_polygon_xy) < 0.005
    assert np.abs(detection.floor_plane - tote_detection.floor_plane).max() < 1e-3


def test_parts_on_a_table_are_a_flat_surface():
    scene = ToteScene(has_bin=False, num_parts=8, table_half_xy=(0.4, 0.3), spacing=0.004, seed=5)
    detection = detect_bin(make_tote_scene(scene))
    assert detection.kind == "flat_surface" and not detection.is_bin
    angle, height = plane_errors(detection.floor_plane, scene.floor_plane(), np.zeros((1, 2)))
    assert angle < 1.0 and height < 0.005
    # The surface outline is the table (0.8 x 0.6 m) within a few cells.
    size = detection.inner_polygon_xy.max(axis=0) - detection.inner_polygon_xy.min(axis=0)
    assert np.allclose(size, [0.8, 0.6], atol=0.03)


def test_interior_mask_keeps_points_inside_and_above_the_floor(tote_detection, tote_points):
    plane = tote_detection.floor_plane
    centre = tote_detection.inner_polygon_xy.mean(axis=0)
    z_floor = -(centre @ plane[:2] + plane[3]) / plane[2]
    points = np.array([[*centre, z_floor + 0.05], [*centre, z_floor - 0.02], [centre[0] + 1.0, centre[1], z_floor],
                       [np.nan, np.nan, np.nan]])
    assert tote_detection.interior_mask(points).tolist() == [True, False, False, False]
    # An organized (H, W, 3) array gives an (H, W) mask.
    assert tote_detection.interior_mask(points.reshape(2, 2, 3)).shape == (2, 2)


def test_robust_extent_ignores_strays(tote_points):
    clean = robust_extent(tote_points)
    rng = np.random.default_rng(0)
    stray = rng.uniform(-20, 20, (len(tote_points) // 100, 3)).astype(np.float32)
    assert np.allclose(robust_extent(np.concatenate([tote_points, stray])), clean, atol=0.02)
    finite = tote_points[np.isfinite(tote_points[:, 0])]
    # Every bound lies within 2 cm of the cloud's own bounds (the scene has no strays).
    assert np.allclose(clean, [finite[:, 0].min(), finite[:, 0].max(), finite[:, 1].min(), finite[:, 1].max()], atol=0.02)


def test_detection_json_round_trip(tote_detection):
    record = json.loads(json.dumps(tote_detection.to_json()))
    back = BinDetection.from_json(record)
    assert back.kind == tote_detection.kind and back.roi == pytest.approx(tote_detection.roi)
    assert np.allclose(back.inner_polygon_xy, tote_detection.inner_polygon_xy, atol=1e-6)


def test_cell_round_trip_and_corrupt_files(tmp_path, tote_detection):
    cell = Cell.from_detection(tote_detection, sources=["empty.npy"], num_points=123)
    path = write_cell(tmp_path / "cell.json", cell)
    back = read_cell(path)
    assert back.version == 1 and back.sources == ("empty.npy",) and back.num_points == 123
    assert np.allclose(back.floor_plane, cell.floor_plane) and back.rim_z == pytest.approx(cell.rim_z)
    # The empty scans' noise travels with the cell (the height prior's threshold scales with it); a cell file
    # from before it was recorded reads as 0.
    assert cell.noise == tote_detection.noise and back.noise == pytest.approx(cell.noise)
    record = cell.to_json()
    old = tmp_path / "old.json"
    old.write_text(json.dumps({k: v for k, v in record.items() if k != "noise"}))
    assert read_cell(old).noise == 0.0
    bad = {"not json": "{", "newer": {**record, "version": 99}, "kind": {**record, "kind": "box"},
           "plane": {**record, "floor_plane": [0, 0, 2, 0]}, "polygon": {**record, "inner_polygon_xy": [[0, 0], [1, 1]]},
           "clockwise": {**record, "inner_polygon_xy": record["inner_polygon_xy"][::-1]},
           "roi": {**record, "roi": [1, 0, 0, 1]}, "rim": {**record, "rim_z": "high"},
           "noise": {**record, "noise": -0.01}}
    for name, value in bad.items():
        target = tmp_path / f"{name}.json"
        target.write_text(value if isinstance(value, str) else json.dumps(value))
        with pytest.raises(InputError, match=str(target)):
            read_cell(target)
    with pytest.raises(FileNotFoundError):
        read_cell(tmp_path / "missing.json")


def test_interior_mask_function_rejects_bad_shapes():
    with pytest.raises(InputError, match="points must"):
        interior_mask(np.zeros((3, 2)), np.eye(3)[:, :2], np.array([0, 0, 1.0, 0]))


def test_detect_bin_rejects_bad_input():
    with pytest.raises(InputError, match="points must have shape"):
        detect_bin(np.zeros((10, 2)))
    with pytest.raises(InputError, match="at least 100 finite points"):
        detect_bin(np.full((500, 3), np.nan, np.float32))


def test_draw_detection_marks_the_outline(tote_detection):
    x_min, x_max, y_min, y_max = tote_detection.roi
    pixel = 0.005
    grid = Grid(origin_xy=(x_min, y_min), pixel_size=pixel,
                shape=(int((y_max - y_min) / pixel) + 1, int((x_max - x_min) / pixel) + 1))
    image = np.zeros((grid.shape[0] * 2, grid.shape[1] * 2, 3), np.uint8)
    drawn = draw_detection(image, grid, tote_detection, draw_roi=False)
    assert not image.any()  # the input is left untouched
    green = (drawn[:, :, 1] > 100) & (drawn[:, :, 0] < 100)
    # The outline's leftmost vertex lands on a green picture pixel (+y up: row counted from the bottom).
    vertex = tote_detection.inner_polygon_xy[np.argmin(tote_detection.inner_polygon_xy[:, 0])]
    col = int(round(((vertex[0] - grid.origin_xy[0]) / pixel + 0.5) * 2 - 0.5))
    row = image.shape[0] - 1 - int(round(((vertex[1] - grid.origin_xy[1]) / pixel + 0.5) * 2 - 0.5))
    assert green[row - 2:row + 3, col - 2:col + 3].any()
    with pytest.raises(ValueError, match="whole multiple"):
        draw_detection(np.zeros((7, 7, 3), np.uint8), grid, tote_detection)


def test_cell_command_end_to_end(tmp_path, tote_points, capsys):
    from binseg.cli import main

    scans = []
    for index in range(2):  # two halves of the scan, merged by the command
        path = tmp_path / f"empty_{index}.npy"
        np.save(path, tote_points[index::2])
        scans.append(str(path))
    out, overlay = tmp_path / "cell.json", tmp_path / "cell.png"
    assert main(["cell", "--empty", *scans, "--out", str(out), "--overlay", str(overlay)]) == 0
    cell = read_cell(out)
    assert cell.kind == "bin" and len(cell.sources) == 2
    assert outline_distance(cell.inner_polygon_xy, np.asarray(bin_truth(TOTE)["inner_rim_polygon_xy"])) < 0.01
    assert overlay.stat().st_size > 1000
    assert "bin interior" in capsys.readouterr().out
    assert main(["cell", "--empty", str(tmp_path / "none.npy"), "--out", str(out)]) == 2


def test_randomized_simulated_tray_matches_its_recorded_truth():
    """A randomized simulated scan (a tray with 3 random parts, 192 x 192) against the exact "bin_truth"
    the simulator records. benchmarks/localization.py --sim gives the share over many such scans."""
    pytest.importorskip("pybullet")
    from binseg.simulation import simulate_scene
    from binseg.simulation.truth import read_bin_truth

    scan = simulate_scene(num_parts=3, workpiece="random", seed=3, resolution=192, scans_per_scene=1, randomize=True)[0]
    truth = read_bin_truth(scan)
    detection = detect_bin(scan.points)
    angle, height = plane_errors(detection.floor_plane, truth["floor_plane"], truth["inner_rim_polygon_xy"])
    assert detection.kind == truth["kind"] == "bin"
    assert angle < 1.0 and height < 0.005
    assert outline_distance(detection.inner_polygon_xy, truth["inner_rim_polygon_xy"]) < 0.01


def test_one_real_bin_filling_the_view_gets_one_outline_at_any_angle(phoxi_dir):
    """The three real scans show one bin from one camera, filling the view, with parts against its walls: each scan,
    as given and turned by 30 degrees about z (the outline turned back), gives an outline within 2 cm of the first
    scan's. Detection version 8 put phoxi_2's 17 cm off when turned: parts along a wall cover the floor strip there,
    and the hull of the floor seen at wall level stopped short of the wall."""
    from scipy.spatial.transform import Rotation

    from binseg.io.layout import read_phoxi_scans

    scans = read_phoxi_scans(phoxi_dir)
    reference = detect_bin(scans[0].points).inner_polygon_xy
    for scan in scans:
        for degrees in (0, 30):
            turn = Rotation.from_euler("z", degrees, degrees=True).as_matrix()
            turned = (scan.points.reshape(-1, 3) @ turn.T).astype(np.float32).reshape(scan.points.shape)
            outline = detect_bin(turned).inner_polygon_xy @ turn[:2, :2]
            assert outline_distance(outline, reference) < 0.02, (scan.name, degrees)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_real_bin_filling_the_view_is_found_around_its_parts(phoxi_dir, index):
    """The real PhoXi bins fill the view and parts cover much of the floor: the interior must hold the
    labelled parts (segmask) and the floor must be level with the lowest labelled background."""
    from binseg.io.layout import read_phoxi_scans

    scan = read_phoxi_scans(phoxi_dir)[index]
    detection = detect_bin(scan.points)
    assert detection.kind == "bin"
    inside = detection.interior_mask(scan.points, tolerance=0.01)
    assert inside[scan.labels == 1].mean() > 0.95
    assert detection.diagnostics["floor_tilt_deg"] < 2.0


def _with_outliers(points: np.ndarray, fraction: float = 0.01, reach: float = 20.0, seed: int = 0) -> np.ndarray:
    """The points followed by `fraction` of them again, each moved up to `reach` metres in a random direction."""
    rng = np.random.default_rng(seed)
    finite = points[np.isfinite(points).all(axis=1)]
    chosen = finite[rng.choice(len(finite), int(round(fraction * len(finite))), replace=False)]
    direction = rng.normal(size=chosen.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return np.concatenate([points, chosen + direction * rng.uniform(0.5, reach, (len(chosen), 1))]).astype(np.float32)


def test_one_percent_outliers_up_to_20_m_leave_the_detection_as_it_is():
    """The detection with 1 % outlier points up to 20 m away is the detection without them (cell sizes
    are quantized and grids start on whole cells, so the few strays that move the extent do not move
    the grid)."""
    points = make_tote_scene(ToteScene(**{**TOTE.__dict__, "spacing": 0.004}))
    clean, noisy = detect_bin(points), detect_bin(_with_outliers(points))
    assert noisy.kind == clean.kind == "bin"
    assert outline_distance(noisy.inner_polygon_xy, clean.inner_polygon_xy) < 0.002
    assert noisy.roi == pytest.approx(clean.roi, abs=0.002)


@pytest.mark.parametrize("localize", [False, True], ids=["plain", "localize"])
def test_one_percent_outliers_up_to_20_m_segment_the_same(tmp_path, localize):
    """Issue 9: 1 % outlier points up to 20 m away change the segmentation by less than 1 IoU point (the
    workpiece sets with and without them, on the scan's own points; the height rule as the model)."""
    pytest.importorskip("torch")
    import sys
    from dataclasses import replace
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from height_rule import PREPROCESS, save_height_rule_checkpoint

    from binseg.segment import Segmenter

    points = make_tote_scene(ToteScene(**{**TOTE.__dict__, "spacing": 0.004}))
    model = save_height_rule_checkpoint(tmp_path / "rule.pt", replace(PREPROCESS, frame_size=256, pixel_size_rule="auto"))
    segmenter = Segmenter.load(model, localize=localize)
    clean = segmenter(points) == 1
    noisy = segmenter(_with_outliers(points))[:len(points)] == 1
    assert clean.sum() > 1000  # the rule finds parts (and, without the interior, the rim)
    iou = (clean & noisy).sum() / (clean | noisy).sum()
    assert iou > 0.99, iou


def test_evaluate_takes_a_cell_and_scores_the_interior_only(tmp_path):
    """`binseg evaluate --cell`: points outside the cell's interior are background, as in segment. The
    height rule calls the toy bin's walls workpiece; with the interior inside them (by hand: the bin is
    0.1 m square, centred, walls 1 cm thick) the walls are background and the IoU rises."""
    pytest.importorskip("torch")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from height_rule import save_height_rule_checkpoint

    from binseg.cli import main
    from binseg.io.layout import Scan, write_dataset_info, write_scan
    from binseg.synthetic import make_toy_scene

    data = tmp_path / "data"
    write_dataset_info(data, {"name": "toy", "source": "sim"})
    for index in range(2):
        cloud = make_toy_scene(seed=index, bin_size=(0.1, 0.1), wall_height=0.02, wall_thickness=0.01,
                               num_parts=3, part_size=(0.03, 0.02), part_thickness=0.01, spacing=0.001)
        write_scan(data, index, Scan(points=cloud.points, labels=cloud.labels, meta={"label_source": "sim"}))
    inner = np.array([[-0.04, -0.04], [0.04, -0.04], [0.04, 0.04], [-0.04, 0.04]])
    cell_file = write_cell(tmp_path / "cell.json", Cell(
        kind="bin", floor_plane=np.array([0.0, 0.0, 1.0, 0.0]), support_plane=None, inner_polygon_xy=inner,
        floor_polygon_xy=inner, rim_z=0.02, floor_z=0.0, roi=(-0.06, 0.06, -0.06, 0.06)))
    model = save_height_rule_checkpoint(tmp_path / "rule.pt")
    reports = {}
    for name, extra in (("plain", []), ("cell", ["--cell", str(cell_file)])):
        assert main(["evaluate", "--model", str(model), "--data", str(data), "--out", str(tmp_path / name),
                     "--no-progress", *extra]) == 0
        reports[name] = json.loads((tmp_path / f"{name}.json").read_text())
    assert reports["cell"]["point_mean_iou"] > reports["plain"]["point_mean_iou"] + 0.05


def test_cell_command_says_so_when_there_is_no_bin(tmp_path, capsys):
    from binseg.cli import main

    scene = ToteScene(has_bin=False, num_parts=8, table_half_xy=(0.4, 0.3), spacing=0.004, seed=5)
    np.save(tmp_path / "table.npy", make_tote_scene(scene))
    assert main(["cell", "--empty", str(tmp_path / "table.npy"), "--out", str(tmp_path / "cell.json")]) == 0
    assert "no bin: flat work surface" in capsys.readouterr().out
    assert read_cell(tmp_path / "cell.json").kind == "flat_surface"


def test_outline_smoothing_drops_one_ray_edge_on_a_coarse_image():
    """On a coarse fine image (9 mm cells, a ray every 13.5 mm) one ray whose edge stands 8 mm out (a flying
    pixel at rim height) must not move the outline: the running median spans at least 5 cells (three rays;
    a median of three drops one outlier). A 15 mm window held the one ray and kept the bump."""
    from binseg.localization.bin import _polygon_from_offsets

    fine_pixel = 0.009
    angle = np.arange(0.0, 2 * np.pi, 1.5 * fine_pixel / 0.2)            # circle of radius 0.2 m
    normals = np.column_stack([np.cos(angle), np.sin(angle)])
    curve = 0.2 * normals
    offsets = np.zeros(len(curve))
    offsets[10] = 0.008
    polygon = _polygon_from_offsets(curve, normals, offsets, 0.75 * fine_pixel)
    radius = np.linalg.norm(polygon, axis=1)
    assert radius.max() < 0.2 + 0.001


@pytest.mark.parametrize("num_parts", [0, 6])
def test_a_shadow_across_the_wall_to_the_view_edge_is_no_way_out_of_the_bin(num_parts):
    """An arm over the bin shadows a 10 cm band from the bin's middle across its wall and the table to the
    view's edge. Were that band a way out, the bin's water would drain through it: without parts the
    outline then lost the shadowed half's rim (3 cm off), with parts the bin was taken for a flat surface.
    Unseen cells between measured ones are unknown, not lower than around them: the bin is whole."""
    scene = ToteScene(num_parts=num_parts, spacing=0.004, hole_fraction=0.0, seed=4)
    points = make_tote_scene(scene)
    shadow = (np.abs(points[:, 0] - 0.05) < 0.05) & (points[:, 1] > 0.0)
    points[shadow] = np.nan
    _check_against_truth(detect_bin(points), scene)


def test_data_hull_is_the_convex_hull_of_the_measured_cells():
    from binseg.localization.bin import _data_hull

    measured = np.zeros((9, 12), dtype=bool)
    measured[[1, 7, 4], [2, 3, 10]] = True          # a triangle's corners
    hull = _data_hull(measured)
    assert hull[4, 4] and hull[4, 9] and hull[2, 3]                  # inside
    assert not hull[0, 0] and not hull[8, 11] and not hull[1, 8]    # outside
    assert hull[measured].all()


def _covered_floor(seed: int = 0):
    """A 0.4 x 0.3 m floor z = 0.5 + 0.01 x - 0.02 y seen by a noisy sensor (8 mm sigma, a RealSense at a
    metre), 85 % of it under parts lying on it whose tops stand 8-150 mm above it: what lies near a full
    bin's floor stands above it, nothing below but noise."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([-0.2, -0.15], [0.2, 0.15], (20_000, 2))
    floor_z = 0.5 + 0.01 * xy[:, 0] - 0.02 * xy[:, 1]
    covered = rng.random(len(xy)) < 0.85
    lift = np.where(covered, rng.uniform(0.008, 0.15, len(xy)), 0.0)
    z = floor_z + lift + rng.normal(0.0, 0.008, len(xy))
    truth = np.array([-0.01, 0.02, 1.0, -0.5]) / np.linalg.norm([-0.01, 0.02, 1.0])
    return np.column_stack([xy, z]), truth


def test_a_floor_under_flat_parts_is_refit_at_its_own_level_not_the_bands_mean():
    from binseg.localization.bin import _floor_level, _refit_floor
    from binseg.localization.plane import angle_between_deg, fit_plane, plane_height

    points, truth = _covered_floor()
    start = np.array([0.0, 0.0, 1.0, -0.5])          # the level plane the candidate search gives
    tolerance = 0.02                                  # 2.5 x the cell noise of such a sensor
    centre = np.array([[0.0, 0.0, 0.5]])
    # The old refit (by hand): least squares on the points within 2 tolerance of the plane, then within
    # 1 tolerance: the parts in the band pull it a centimetre up.
    old = start
    for band in (2 * tolerance, tolerance):
        old = fit_plane(points[np.abs(plane_height(old, points)) < band])
    assert plane_height(old, centre)[0] < -0.008
    plane, _ = _refit_floor(points, start, tolerance)
    assert abs(plane_height(plane, centre)[0]) < 0.004       # at the centre, within 4 mm of the true floor
    assert angle_between_deg(plane, truth) < 0.5
    # The level alone: the mode of the heights.
    assert abs(_floor_level(plane_height(truth, points), tolerance)) < 0.004


def test_a_floor_level_with_the_rim_sits_at_the_floors_mode():
    from binseg.localization.bin import _level_with_rim
    from binseg.localization.plane import plane_height

    points, truth = _covered_floor(1)
    # A rim 0.2 m above the floor, parallel to it, seen all round (a ring of cells).
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rim_xy = np.column_stack([0.22 * np.cos(angle), 0.17 * np.sin(angle)])
    rim = np.column_stack([rim_xy, 0.7 + 0.01 * rim_xy[:, 0] - 0.02 * rim_xy[:, 1]])
    plane = _level_with_rim(points, np.array([0.0, 0.0, 1.0, -0.505]), rim, tolerance=0.02)
    assert np.allclose(plane[:3], truth[:3], atol=1e-6)
    assert abs(plane[3] - truth[3]) < 0.004
    # The old level (by hand): the median of the points within 1 tolerance of the plane, over 5 mm higher.
    height = plane_height(truth, points)
    assert np.median(height[np.abs(height - 0.005) < 0.02]) > 0.005


@pytest.mark.parametrize("num_parts", [0, 6])
def test_a_bin_whose_inner_walls_are_unseen_all_round_is_a_bin(num_parts):
    """A sensor far above or at a slant sees the rim top and the floor's middle, not the inner walls nor
    the floor beside them: the basin then borders on cells without data (filled at the rim's height) all
    round. Those counted half against its wall share (0 of ~all measured: < 0.5), and the bin was taken for
    a flat surface (by hand, with main's bin.py: kind flat_surface, outline 3-11 cm off). The border is
    now looked at past them: the wall beyond holds the water."""
    scene = ToteScene(num_parts=num_parts, draft_deg=5.0, spacing=0.004, hole_fraction=0.0, seed=4)
    points = make_tote_scene(scene)
    inside = (np.abs(points[:, 0]) < 0.28) & (np.abs(points[:, 1]) < 0.18)           # within the rim outline
    below_rim = points[:, 2] < np.nanmax(points[:, 2]) - 0.01
    band = (np.abs(points[:, 0]) > 0.24) | (np.abs(points[:, 1]) > 0.14)              # 4 cm in from the rim
    points[inside & below_rim & band] = np.nan
    detection = detect_bin(points)
    _check_against_truth(detection, scene)
    assert detection.diagnostics["wall_share"] > 0.9


def test_a_floor_plane_is_no_slant_across_part_tops_with_floor_below_it():
    """A full bin: few flat floor cells, many flat part tops on a slant (z = 12 mm + 0.05 x, 2.9 degrees)
    and, between them, sloped cells (part sides, floor slivers) at the floor's level. Counted on the flat
    cells only, the slant had almost nothing below it and became the floor (which _candidates, counting
    all cells, then rejected: no bin); counted on all of the basin's cells it has, and the level plane
    through the lowest cells is the floor."""
    from binseg.localization.bin import _lowest_plane
    from binseg.localization.plane import plane_tilt_deg

    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-0.2, -0.12, 20), rng.uniform(-0.15, 0.15, 20), rng.normal(0, 0.0005, 20)])
    xy = rng.uniform([-0.2, -0.15], [0.2, 0.15], (120, 2))
    tops = np.column_stack([xy, 0.012 + 0.05 * xy[:, 0] + rng.normal(0, 0.0005, 120)])
    flat = np.vstack([floor, tops])
    xy = rng.uniform([-0.2, -0.15], [0.2, 0.15], (300, 2))
    support = np.vstack([flat, np.column_stack([xy, rng.uniform(0.0, 0.004, 300)])])
    slant = _lowest_plane(flat, tolerance=0.005, min_cells=30, seed=0)
    assert plane_tilt_deg(slant) > 2.5                       # the old count: the slant
    plane = _lowest_plane(flat, tolerance=0.005, min_cells=30, seed=0, support=support)
    assert plane_tilt_deg(plane) < 0.5
    assert abs(plane[3] / plane[2]) < 0.005                  # at the floor (z = 0) within 5 mm


@pytest.mark.parametrize("seed", [0, 5])
def test_the_table_seen_under_a_drafted_wall_is_no_floor(seed):
    """A drafted bin (12 degrees) on 5 cm feet, seen 26 degrees from straight down: the camera sees the table
    under the walls that lean towards it, inside the rim and 7 cm below the floor. Counted as floor, the
    table there was the floor (-70 mm on both seeds before _support_under_wall); it lies level with the
    table around the bin, so it is left out, and the floor is found within 5 mm of the truth."""
    fixed = dict(bin_style="drafted", draft_deg=12.0, foot_height=0.05, tilt_deg=26.0, support="table", robot=False,
                 num_neighbours=0, num_clutter=0, sensor="phoxi-m", bin_depth=0.25, floor_fillet=0.0)
    _assert_floor_found_in_simulated_cell(fixed, seed=seed, resolution=256)


def _assert_floor_found_in_simulated_cell(fixed: dict, *, seed: int, resolution: int) -> None:
    """Five washers dropped in a randomized cell with these factors fixed: a bin, its floor within 1 degree and
    5 mm of the truth."""
    pytest.importorskip("pybullet")
    from binseg.simulation import simulate_scene
    from binseg.simulation.truth import read_bin_truth

    scan = simulate_scene(workpiece="washer", num_parts=5, seed=seed, resolution=resolution, scans_per_scene=1,
                          randomize=True, factors=fixed)[0]
    truth = read_bin_truth(scan)
    detection = detect_bin(scan.points)
    angle, height = plane_errors(detection.floor_plane, truth["floor_plane"], truth["inner_rim_polygon_xy"])
    assert detection.kind == "bin"
    assert angle < 1.0 and height < 0.005


@pytest.mark.parametrize("seed", [1, 2])
def test_the_conveyor_seen_under_a_drafted_wall_is_no_floor(seed):
    """A drafted bin on 5 cm feet on a conveyor narrower than the bin, seen 26 degrees from straight down past
    a robot (the cell of u4/test/0-t_plate/000004): the belt under the wall, 7 cm below the floor, was the
    floor (68.7 mm low on both seeds), because the nearest flat cell outside the basin was the rim top, not
    the belt beyond it. The support is looked for below the basin's contents only."""
    fixed = dict(scene_kind="bin", bin_style="drafted", bin_length=0.513, bin_width=0.448, bin_depth=0.242,
                 draft_deg=10.18, corner_radius=0.0087, floor_fillet=0.0, wall=0.024, rim_width=0.0218,
                 lip_height=0.0, num_ribs=0, foot_height=0.0486, sag=0.0, crush=0.0, notch_depth=0.0,
                 bin_yaw_deg=-1.21, support="conveyor", support_height=0.6227, num_neighbours=1, num_clutter=6,
                 robot=True, sensor="phoxi-l", standoff=1.681, tilt_deg=25.93, azimuth_deg=-178.87,
                 roll_deg=-92.13, aim_offset_x=0.0309, aim_offset_y=-0.0783)
    _assert_floor_found_in_simulated_cell(fixed, seed=seed, resolution=384)


def test_the_floor_cut_widens_with_the_scans_noise():
    """interior_mask keeps points down to 5 mm below the floor, or 3 sigma of the scan's noise when more: a
    floor that parts cover, seen by a noisy sensor, is located high, and the parts under that level must stay
    the network's to label. The noise travels through to_json / from_json; a record without it is quiet."""
    from binseg.localization.bin import BinDetection

    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    quiet = BinDetection(kind="bin", floor_plane=np.array([0.0, 0.0, 1.0, 0.0]), support_plane=None,
                         inner_polygon_xy=square, floor_polygon_xy=square, rim_z=0.2, floor_z=0.0,
                         roi=(-1.0, 1.0, -1.0, 1.0))
    noisy = BinDetection.from_json({**quiet.to_json(), "noise": 0.01})
    points = np.array([[0.0, 0.0, -0.004], [0.0, 0.0, -0.02], [0.0, 0.0, -0.04], [2.0, 0.0, 0.0]])
    assert quiet.interior_mask(points).tolist() == [True, False, False, False]
    assert noisy.interior_mask(points).tolist() == [True, True, False, False]      # 3 x 10 mm
    assert noisy.interior_mask(points, tolerance=0.005).tolist() == [True, False, False, False]
    record = quiet.to_json()
    record.pop("noise")
    assert BinDetection.from_json(record).noise == 0.0
    with pytest.raises(InputError, match="noise"):
        BinDetection.from_json({**record, "noise": "loud"})


def test_parts_heaped_above_the_rim_of_a_shallow_tray_leave_its_outline_whole():
    # A bar lying across a 5 cm tray from wall to wall, 3 cm above the rim, splits the opening in two
    # pockets; the bin is both, and its outline the whole rim, not the pocket under the view centre.
    scene = ToteScene(depth=0.05, draft_deg=0.0, num_parts=0, hole_fraction=0.0, seed=3)
    points = make_tote_scene(scene)
    on_bar = (np.abs(points[:, 0] - 0.1) < 0.04) & (np.abs(points[:, 1]) < 0.18 + 0.025)
    points[on_bar, 2] = 0.08
    truth = bin_truth(scene)
    detection = detect_bin(points)
    assert detection.is_bin
    angle, height = plane_errors(detection.floor_plane, truth["floor_plane"], truth["inner_rim_polygon_xy"])
    assert angle < 1 and height < 0.005
    assert outline_distance(detection.inner_polygon_xy, truth["inner_rim_polygon_xy"]) < 0.01


def test_enclosed_pockets_join_the_pockets_a_heap_splits_off_and_nothing_else():
    from binseg.localization.bin import _enclosed_pockets

    above = np.zeros((20, 30))                       # heights above the floor plane
    wall = np.zeros((20, 30), dtype=bool)
    wall[2:18, 2:28] = True
    wall[4:16, 4:26] = False                         # a ring two cells wide around the opening
    wall[4:16, 12:14] = True                         # a heap of parts from wall to wall
    wall[9, 3] = False                               # a dropout inside the ring band: a hole, no pocket
    wall[8:12, 19:23] = True                         # a part in the right pocket; a low patch (the support)
    above[wall] = 0.06
    interior = np.zeros_like(wall)
    interior[4:16, 4:12] = True                      # the pocket the coarse basin found
    pocket = np.zeros_like(wall)
    pocket[4:16, 14:26] = True
    pocket &= ~wall
    below = ~wall
    joined = _enclosed_pockets(interior, wall, below, above, level=0.025, noise=0.001)
    np.testing.assert_array_equal(joined, interior | pocket)
    assert not joined[9, 3]
    # The same pocket lower than the floor (the support seen between the bin and an arm) stays out.
    above[pocket] = -0.05
    np.testing.assert_array_equal(_enclosed_pockets(interior, wall, below, above, level=0.025, noise=0.001), interior)


# --- the rounded-rectangle outline (bin._boxy_outline) -------------------------------------------------------

def _noisy_edges(outline: np.ndarray, *, noise: float, pulled_in: float, seed: int) -> np.ndarray:
    """Rim edges along a closed outline every 4 mm with noise, a share of them pulled 3 cm towards the centre (parts
    against the wall)."""
    from binseg.localization.scenes import _densify

    rng = np.random.default_rng(seed)
    edges = _densify(outline, 0.004)
    edges = edges + rng.normal(0.0, noise, edges.shape)
    pulled = rng.random(len(edges)) < pulled_in
    towards = edges.mean(axis=0) - edges[pulled]
    edges[pulled] += 0.03 * towards / np.linalg.norm(towards, axis=1, keepdims=True)
    return edges


def test_rim_edges_on_a_rounded_rectangle_give_it_back_despite_parts_against_the_wall():
    from binseg.localization.bin import _boxy_outline
    from binseg.localization.scenes import outline_distance

    for radius, yaw in ((0.03, 12.0), (0.0, -35.0), (0.08, 80.0)):
        scene = ToteScene(inner_half_xy=(0.25, 0.17), corner_radius=radius, yaw_deg=yaw, centre_xy=(0.05, -0.03))
        truth = np.asarray(bin_truth(scene)["inner_rim_polygon_xy"])  # the scene's own outline, not the fit's
        edges = _noisy_edges(truth, noise=0.002, pulled_in=0.1, seed=1)
        rough = cv2.convexHull(edges.astype(np.float32)).reshape(-1, 2).astype(np.float64)  # a start 2-5 mm out
        fitted = _boxy_outline(edges, rough, tolerance=0.006, step=0.003)
        assert fitted is not None
        assert outline_distance(fitted, truth) < 0.002, (radius, yaw)
        assert outline_distance(rough, truth) > 0.004  # what the fit started from was further off


def test_oval_or_bulging_rims_keep_their_own_outline_or_one_within_a_centimetre():
    from binseg.localization.bin import _boxy_outline
    from binseg.localization.scenes import outline_distance

    turn = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    side = np.linspace(-1, 1, 100)
    bulge = 0.025 * (1 - side ** 2)                                            # a soft tote's sides, 2.5 cm out
    soft = np.concatenate([np.column_stack([0.25 + bulge, 0.17 * side]), np.column_stack([-0.25 * side, 0.17 + bulge]),
                           np.column_stack([-0.25 - bulge, -0.17 * side]), np.column_stack([0.25 * side, -0.17 - bulge])])
    for outline in (np.column_stack([0.3 * np.cos(turn), 0.1 * np.sin(turn)]), soft):  # a long oval tub, a soft tote
        edges = _noisy_edges(outline, noise=0.001, pulled_in=0.0, seed=2)
        assert _boxy_outline(edges, outline, tolerance=0.006, step=0.003) is None
    # A rounder oval passes the share of edges within the tolerance: its rectangle stays within a centimetre.
    oval = np.column_stack([0.2 * np.cos(turn), 0.15 * np.sin(turn)])
    fitted = _boxy_outline(_noisy_edges(oval, noise=0.001, pulled_in=0.0, seed=2), oval, tolerance=0.006, step=0.003)
    assert fitted is None or outline_distance(fitted, oval) < 0.01
    circle = np.column_stack([0.2 * np.cos(turn), 0.2 * np.sin(turn)])        # a round bucket: radius = half side
    fitted = _boxy_outline(_noisy_edges(circle, noise=0.001, pulled_in=0.0, seed=2), circle, tolerance=0.006,
                           step=0.003)
    assert fitted is not None and outline_distance(fitted, circle) < 0.002


def test_the_rounded_rectangle_distance_derivatives_match_central_differences():
    from binseg.localization.bin import _rounded_rectangle_distance

    params = np.array([0.1, -0.2, 0.3, 0.2, 0.4, 0.05])
    xy = np.random.default_rng(0).uniform(-0.6, 0.6, (500, 2))
    distance, jacobian = _rounded_rectangle_distance(params, xy, jacobian=True)
    assert np.array_equal(distance, _rounded_rectangle_distance(params, xy))
    h = 1e-7
    numeric = np.column_stack([(_rounded_rectangle_distance(params + h * e, xy)
                                - _rounded_rectangle_distance(params - h * e, xy)) / (2 * h) for e in np.eye(6)])
    assert np.abs(jacobian - numeric).max() < 1e-6
    # A point on a side, one on a corner's arc, one inside: distances by hand (angle 0, centre 0).
    flat = np.array([0.0, 0.0, 0.3, 0.2, 0.0, 0.05])
    on = np.array([[0.3, 0.0], [0.25 + 0.05 / np.sqrt(2), 0.15 + 0.05 / np.sqrt(2)], [0.0, 0.1], [0.4, 0.3]])
    expected = [0.0, 0.0, -0.1, np.hypot(0.15, 0.15) - 0.05]
    assert np.allclose(_rounded_rectangle_distance(flat, on), expected, atol=1e-12)


@pytest.mark.parametrize("scene", [
    TOTE,
    ToteScene(draft_deg=0.0, corner_radius=0.0, num_parts=0, spacing=0.003, seed=1),
    ToteScene(draft_deg=18.0, depth=0.3, neighbour=(0.12, 0.15, 0.3), spacing=0.003, seed=2),
], ids=["tote", "square-box", "sloped-with-neighbour"])
def test_box_outlines_are_placed_within_3_mm(scene):
    # The running medians alone left these 3.8-5.8 mm off (square corners rounded off, a side's noise followed).
    from binseg.localization.scenes import outline_distance

    detection = detect_bin(make_tote_scene(scene))
    assert outline_distance(detection.inner_polygon_xy, np.asarray(bin_truth(scene)["inner_rim_polygon_xy"])) < 0.003


def test_tilted_frame_moves_scan_and_truth_together_and_detection_follows():
    """scenes.tilted_frame (benchmarks/localization.py --frame-tilt): the truth floor plane turns by the angle,
    the floor outline's corners stay on it, NaN rows stay NaN; and the tote found in the tilted frame is
    judged as well as in the level one (the detection does not lean on the simulator's level worlds)."""
    from binseg.localization.scenes import tilted_frame

    scene = ToteScene(num_parts=6, spacing=0.006, floor_tilt_deg=(0.0, 0.0))
    points = make_tote_scene(scene)
    points[:5] = np.nan
    truth = bin_truth(scene)
    moved_points, moved = tilted_frame(points, truth, 1.5, seed=4)
    angle, _ = plane_errors(moved["floor_plane"], np.asarray(truth["floor_plane"]), np.zeros((1, 2)))
    assert angle == pytest.approx(1.5, abs=1e-6)
    np.testing.assert_array_equal(np.isnan(moved_points), np.isnan(points))
    # The floor outline's corners, moved in 3-D, lie on the moved plane: their heights above it are 0.
    corners = np.column_stack([np.asarray(truth["inner_floor_polygon_xy"]), np.zeros(len(truth["inner_floor_polygon_xy"]))])
    plane = moved["floor_plane"]
    moved_xy = np.asarray(moved["inner_floor_polygon_xy"])
    # x, y of each moved corner with the plane's z there is the corner moved: same distance to the pivot.
    z = -(moved_xy @ plane[:2] + plane[3]) / plane[2]
    pivot = np.array([*np.asarray(truth["inner_floor_polygon_xy"]).mean(axis=0), 0.0])
    np.testing.assert_allclose(np.linalg.norm(np.column_stack([moved_xy, z]) - pivot, axis=1),
                               np.linalg.norm(corners - pivot, axis=1), atol=1e-9)
    outlines = []
    for cloud, record in ((points, truth), (moved_points, moved), tilted_frame(points, truth, 1.5, seed=5)):
        detection = detect_bin(cloud)
        angle, height = plane_errors(detection.floor_plane, np.asarray(record["floor_plane"]),
                                     np.asarray(record["inner_rim_polygon_xy"]))
        assert detection.kind == "bin" and angle < 0.3 and height < 0.003
        outlines.append(outline_distance(detection.inner_polygon_xy, np.asarray(record["inner_rim_polygon_xy"])))
    # The outline moves by a fine cell (3-5 mm here) with the grid's phase, tilted or not (level: 8.8 mm).
    assert max(outlines[1:]) < outlines[0] + 0.005


def _floor_with_plates(seed: int, *, thickness: float, cover: float, noise: float = 0.008, num: int = 20000):
    """(num, 3) points of a 0.5 m floor at z = 0 seen with `noise` metres of noise, `cover` of its 5 cm squares
    under plates `thickness` thick (a bin of flat parts seen by a far stereo sensor)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 0.5, (num, 2))
    square = np.floor(xy / 0.05).astype(int)
    plate = rng.random((10, 10)) < cover
    z = np.where(plate[square[:, 0], square[:, 1]], thickness, 0.0) + rng.normal(0.0, noise, num)
    return np.column_stack([xy, z])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_patch_floor_level_finds_the_floor_under_a_layer_of_plates(seed):
    """Half a floor under 15 mm plates, 8 mm of noise a point: the points' densest height (_floor_level) lies
    between floor and plates, the lowest layer of 2 cm patch medians on the floor (truth: z = 0)."""
    from binseg.localization.bin import _floor_level, _patch_floor_level

    points = _floor_with_plates(seed, thickness=0.015, cover=0.5)
    level = np.array([0.0, 0.0, 1.0, 0.0])
    assert _floor_level(points[:, 2], 0.02) > 0.004
    assert abs(_patch_floor_level(points, level, 0.02)) < 0.001
    # The support seen under a drafted wall, 6 cm below, is no floor layer.
    rng = np.random.default_rng(seed)
    support = np.column_stack([rng.uniform(0.0, 0.5, (3000, 2)), rng.normal(-0.06, 0.008, 3000)])
    assert abs(_patch_floor_level(np.concatenate([points, support]), level, 0.02)) < 0.001
    # Too few points for five full patches: no level.
    assert _patch_floor_level(points[:30], level, 0.02) is None


@pytest.mark.parametrize("seed", [0, 3])
def test_a_tray_whose_rim_corner_is_unseen_over_decimetres_is_a_bin(seed):
    """A sensor's near range cuts the rim nearest the camera, and the support beyond lies in its shadow: 15 cm
    unseen across a 5 cm tray's corner. The nearest heights (floor inside, support outside) drained the tray:
    a flat surface. The second try fills the patch at its border's highest height (the rim's) and finds it."""
    scene = ToteScene(depth=0.05, draft_deg=0.0, num_parts=4, hole_fraction=0.0, seed=seed, spacing=0.004)
    points = make_tote_scene(scene)
    truth = bin_truth(scene)
    half_x, half_y = scene.inner_half_xy
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    corner = (x > 0.1) & (y < 0.0) & (x < half_x + 0.15) & (y > -half_y - 0.15)
    points[corner & ((z > truth["floor_z"] + 0.01) | (x > half_x) | (y < -half_y))] = np.nan
    detection = detect_bin(points)
    _check_against_truth(detection, scene)
    assert detection.diagnostics["second_try"]
    assert not detect_bin(make_tote_scene(scene)).diagnostics["second_try"]   # the whole tray: found at once


def test_fill_missing_highest_fills_each_wide_patch_at_its_borders_highest_height():
    from binseg.localization.bin import _fill_missing

    top = np.full((9, 12), 0.1)
    top[:, 6:] = 0.3                       # a wall to the right
    top[2:7, 2:9] = np.nan                 # a patch wider than the growth, bordering both
    top[0, 0] = np.nan                     # a cell the growth fills
    exits = np.zeros(top.shape, dtype=bool)
    nearest = _fill_missing(top, exits, steps=1, fill_all=True)
    highest = _fill_missing(top, exits, steps=1, fill_all="highest")
    assert nearest[4, 3] == pytest.approx(0.1) and nearest[4, 7] == pytest.approx(0.3)
    assert np.allclose(highest[3:6, 3:8], 0.3)         # the core: the border's highest, 0.3
    assert highest[0, 0] == pytest.approx(0.1) and np.isfinite(highest).all()
