"""Segmenter and `binseg segment` against a hand-computed truth: a height-rule stand-in model
(tests/height_rule.py: a real U-Net checkpoint whose answer is known) on a scene of boxes on a floor, through
both backends; labels in input order, NaN handling, organized shapes, mask.png orientation, --roi,
--pixel-size-auto, stray points, bad models. test_default_model.py checks the shipped weights."""

import json

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from binseg._checks import InputError  # noqa: E402
from binseg.cli import main  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.network.build import create_model  # noqa: E402
from binseg.network.checkpoint import save_checkpoint  # noqa: E402
from binseg.segment import Segmenter  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402
from binseg.types import BACKGROUND, WORKPIECE  # noqa: E402
from height_rule import BOX_HEIGHT, BOXES, PIXEL, PREPROCESS, box_scene, save_height_rule_checkpoint  # noqa: E402

BACKEND_NAMES = ["torch", pytest.param("onnx", marks=pytest.mark.skipif(
    __import__("importlib").util.find_spec("onnxruntime") is None, reason="onnxruntime not installed"))]


@pytest.fixture(scope="module")
def rule_model(tmp_path_factory):
    return save_height_rule_checkpoint(tmp_path_factory.mktemp("rule") / "rule.pt")


@pytest.fixture(scope="module")
def boxes():
    return box_scene()


@pytest.fixture(scope="module", params=BACKEND_NAMES)
def segmenter(request, rule_model):
    return Segmenter.load(rule_model, backend=request.param)


def test_labels_equal_the_hand_truth_in_input_order(segmenter, boxes):
    # The truth: every point on a box is workpiece (the box cells are above the mean height), nothing else.
    assert 0.05 < boxes.labels.mean() < 0.5
    result = segmenter.segment(boxes.points)
    assert result.labels.dtype == np.uint8
    assert np.array_equal(result.labels, boxes.labels)
    order = np.random.default_rng(0).permutation(boxes.num_points)
    assert np.array_equal(segmenter(boxes.points[order]), boxes.labels[order])


def test_cell_mask_is_the_boxes_on_the_grid(segmenter, boxes):
    result = segmenter.segment(boxes.points)
    grid = result.prepared.depth_map.grid
    assert grid.origin_xy == (0.0, 0.0) and grid.shape == (41, 51)
    x, y = grid.cell_centres()
    expected = np.zeros(grid.shape, bool)
    for x_min, x_max, y_min, y_max in BOXES:
        expected |= ((x[None, :] >= x_min - 1e-9) & (x[None, :] <= x_max + 1e-9)
                     & (y[:, None] >= y_min - 1e-9) & (y[:, None] <= y_max + 1e-9))
    assert np.array_equal(result.cell_mask, expected)


def test_frame_crop_gives_background(rule_model, boxes):
    # A 32-pixel frame holds 32 of the 51 columns (offset (32 - 51) // 2 = -10) and of the 41 rows (offset
    # -5): the 10 lowest-x columns (where most of the first box lies), the 9 highest-x ones, the 5 lowest-y
    # and the 4 highest-y rows are cropped away and labelled background.
    config = PreprocessConfig(pixel_size=PIXEL, pixel_size_rule="fixed", frame_size=32, fill_kernel=3)
    segmenter = Segmenter(Segmenter.load(rule_model, backend="torch")._predict_logits, config, info={}, backend="torch")
    result = segmenter.segment(boxes.points)
    col = np.round(boxes.points[:, 0] / PIXEL).astype(int)
    row = np.round(boxes.points[:, 1] / PIXEL).astype(int)
    in_frame = (col >= 10) & (col < 42) & (row >= 5) & (row < 37)
    assert result.prepared.framing.offset == (-5, -10)
    assert 0 < (in_frame & (boxes.labels == WORKPIECE)).sum() < (boxes.labels == WORKPIECE).sum()
    assert np.array_equal(result.labels, np.where(in_frame, boxes.labels, BACKGROUND))


def test_torch_and_onnx_backends_agree_with_the_truth(rule_model, boxes):
    pytest.importorskip("onnxruntime")
    for backend in ("torch", "onnx", "auto"):
        assert np.array_equal(Segmenter.load(rule_model, backend=backend)(boxes.points), boxes.labels), backend
    assert Segmenter.load(rule_model).backend == "onnx"  # auto, where onnxruntime is installed


def test_auto_backend_falls_back_to_torch_without_onnxruntime(rule_model, boxes, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed: importing it fails
    segmenter = Segmenter.load(rule_model)
    assert segmenter.backend == "torch" and np.array_equal(segmenter(boxes.points), boxes.labels)


def test_nan_points_are_background_and_counted(segmenter, boxes):
    points = boxes.points.copy()
    points[::7] = np.nan
    result = segmenter.segment(points)
    assert result.num_missing == len(points[::7])
    expected = boxes.labels.copy()
    expected[::7] = BACKGROUND
    assert np.array_equal(result.labels, expected)


def test_organized_cloud_keeps_its_shape(segmenter, boxes):
    rows, cols = 41, 51  # box_scene lays its points out row by row (y), so it is an organized cloud
    labels = segmenter(boxes.points.reshape(rows, cols, 3))
    assert labels.shape == (rows, cols)
    assert np.array_equal(labels, boxes.labels.reshape(rows, cols))


@pytest.mark.parametrize("distance", [2.0, 4.0, 15.0])
def test_a_stray_point_changes_neither_grid_nor_labels(segmenter, boxes, distance):
    clean = segmenter.segment(boxes.points)
    stray = np.vstack([boxes.points, [[0.05 + distance, 0.04, 0.5]]]).astype(np.float32)
    result = segmenter.segment(stray)
    assert result.prepared.depth_map.grid == clean.prepared.depth_map.grid
    assert np.array_equal(result.labels[:-1], boxes.labels)
    assert result.labels[-1] == BACKGROUND and result.num_outside == 1


def test_segment_command_writes_every_output(tmp_path, rule_model, boxes):
    np.save(tmp_path / "scan.npy", boxes.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(rule_model), "--out", str(out)]) == 0
    names = {"workpiece.ply", "background.ply", "labels.npy", "mask.png", "overlay.png", "report.json"}
    assert names <= {p.name for p in out.iterdir()}
    report = json.loads((out / "report.json").read_text())
    labels = np.load(out / "labels.npy")
    assert np.array_equal(labels, boxes.labels)
    assert report["counts"]["workpiece_points"] == int((boxes.labels == 1).sum())
    assert set(report["timings_ms"]) >= {"load", "project", "fill", "network", "back_map", "write", "total"}
    from binseg.io.clouds import read_cloud

    workpiece = read_cloud(out / "workpiece.ply").points
    assert len(workpiece) == int((boxes.labels == 1).sum())
    assert np.allclose(workpiece[:, 2], BOX_HEIGHT)


def test_mask_png_is_drawn_with_y_up(tmp_path, rule_model, boxes):
    np.save(tmp_path / "scan.npy", boxes.points)
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(rule_model), "--out", str(tmp_path)]) == 0
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (41, 51) and set(np.unique(mask)) == {0, 255}
    # The large box spans y 50-76 mm (grid rows 25-38) and x 10-40 mm (cols 5-20); drawn with +y up,
    # row 0 of the picture is grid row 40, so the box occupies picture rows 40-38=2 .. 40-25=15.
    picture_rows = np.flatnonzero((mask[:, 5:21] == 255).all(axis=1))
    assert picture_rows.tolist() == list(range(2, 16))
    assert (mask[:2] == 0).all() and (mask[-1] == 0).all()


def test_segment_roi_limits_the_grid(tmp_path, rule_model, boxes):
    # Only the right half (x >= 50 mm): the small box is the only workpiece left; points outside are background.
    np.save(tmp_path / "scan.npy", boxes.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(rule_model), "--out", str(out),
                 "--roi", "0.05", "0.1", "0", "0.08"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["grid"]["origin_xy"] == [0.05, 0.0] and report["grid"]["shape"] == [41, 26]
    inside = boxes.points[:, 0] >= 0.05 - PIXEL / 2
    assert np.array_equal(np.load(out / "labels.npy"), np.where(inside, boxes.labels, BACKGROUND))
    assert report["counts"]["outside_grid_points"] == int((~inside).sum())


def test_pixel_size_auto_lets_a_large_bin_use_coarser_pixels(tmp_path, rule_model):
    # 0.2 m at the model's fixed 2 mm needs 101 cells > 64; with --pixel-size-auto the smallest listed size
    # that fits is 4 mm (51 cells; 3 mm would need 68).
    scene = box_scene(size=(0.2, 0.2), boxes=((0.02, 0.08, 0.12, 0.18),))
    np.save(tmp_path / "big.npy", scene.points)
    pixel_sizes = {}
    for flag in ([], ["--pixel-size-auto"]):
        out = tmp_path / f"out{len(flag)}"
        assert main(["segment", str(tmp_path / "big.npy"), "--model", str(rule_model), "--out", str(out), *flag]) == 0
        pixel_sizes[bool(flag)] = json.loads((out / "report.json").read_text())["grid"]["pixel_size"]
    assert pixel_sizes == {False: 0.002, True: 0.004}


@pytest.mark.parametrize("make_points, extra, message", [
    # a 740 x 560 mm bin written in millimetres and read as metres
    (lambda rng: rng.uniform([0, 0, 0], [740, 560, 200], (3000, 3)), [], "--units mm"),
    (lambda rng: rng.uniform(-1e9, 1e9, (3000, 3)), [], "--units"),
    (lambda rng: rng.uniform([0, 0, 0], [0.1, 0.08, 0.02], (3000, 3)), ["--pixel-size", "0.001"], "--pixel-size"),
])
def test_grids_too_large_are_refused_with_the_option_to_change(tmp_path, capsys, make_points, extra, message):
    np.save(tmp_path / "scan.npy", make_points(np.random.default_rng(0)).astype(np.float32))
    out = tmp_path / "out"
    assert main(["project", str(tmp_path / "scan.npy"), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_mm_cloud_is_refused_without_units_and_right_with_them(tmp_path, capsys, rule_model, boxes):
    np.save(tmp_path / "mm.npy", boxes.points * 1000)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "mm.npy"), "--model", str(rule_model), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--units mm" in err and "Traceback" not in err and not out.exists()
    assert main(["segment", str(tmp_path / "mm.npy"), "--model", str(rule_model), "--out", str(out),
                 "--units", "mm"]) == 0
    assert np.array_equal(np.load(out / "labels.npy"), boxes.labels)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    torch.manual_seed(0)
    model = create_model("unet", base_channels=4, levels=2)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(path, model, arch="unet", hyper={"base_channels": 4, "levels": 2},
                    preprocess=PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=64,
                                                fill_kernel=3), meta={"note": "random weights, for tests"})
    return path


@pytest.fixture(scope="module")
def scene():
    return make_toy_scene(seed=4, bin_size=(0.1, 0.08), num_parts=3, part_size=(0.03, 0.02), spacing=0.0015)


def test_several_inputs_get_one_folder_each(tmp_path, capsys, rule_model, boxes):
    order = np.random.default_rng(1).permutation(boxes.num_points)
    np.save(tmp_path / "a.npy", boxes.points)
    np.save(tmp_path / "b.npy", boxes.points[order])
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "*.npy"), "--model", str(rule_model), "--out", str(out)]) == 0
    assert np.array_equal(np.load(out / "a" / "labels.npy"), boxes.labels)
    assert np.array_equal(np.load(out / "b" / "labels.npy"), boxes.labels[order])
    # A bad scan among good ones: the others are still segmented, the failure reported, the exit code 2.
    (tmp_path / "c.npy").write_bytes(b"broken")
    assert main(["segment", str(tmp_path / "*.npy"), "--model", str(rule_model), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "c.npy" in err and "1 of 3 scans failed" in err and "Traceback" not in err
    assert (tmp_path / "o2" / "a" / "labels.npy").is_file() and (tmp_path / "o2" / "b" / "labels.npy").is_file()


def test_bad_models_exit_2_without_output(tmp_path, capsys, scene):
    np.save(tmp_path / "scan.npy", scene.points)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    for model, message in (("junk.pt", "not a readable binseg checkpoint"),
                           ("foreign.pt", "must be a binseg checkpoint"),
                           ("missing.pt", "model file not found")):
        out = tmp_path / f"out_{model}"
        assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(tmp_path / model), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
        assert not out.exists()


def test_a_located_bin_too_large_for_the_frame_is_segmented_in_its_centre_not_refused(tiny_model):
    # A 1.0 x 0.7 m tote needs 105 cells at 10 mm: more than the tiny model's 64 frame. A roi the user gives that
    # large is refused (below); a located one is not the user's to change: its centre 0.64 m is segmented, its
    # interior still limits the workpiece, and the points beyond the frame are background.
    from binseg.localization.scenes import ToteScene, make_tote_scene

    points = make_tote_scene(ToteScene(inner_half_xy=(0.5, 0.35), num_parts=6, spacing=0.008))
    result = Segmenter.load(tiny_model, localize=True, track_bin=False).segment(points)
    assert result.region is not None and result.region.is_bin
    assert "of the located bin" in result.view and result.prepared.depth_map.grid.pixel_size == 0.01
    assert result.frame_mask.shape == (64, 64)
    finite = np.isfinite(points).all(axis=1)
    outside = finite & ~result.region.interior_mask(points)
    cell = result.prepared.depth_map.point_cell
    in_frame = result.prepared.framing.cells_in_frame().ravel()
    cropped = (cell >= 0) & ~in_frame[np.maximum(cell, 0)]
    assert outside.any() and np.all(result.labels[outside] == BACKGROUND)
    assert cropped.sum() > 100 and np.all(result.labels[cropped] == BACKGROUND)


def test_a_wide_view_without_a_bin_is_segmented_in_its_centre_at_the_coarsest_pixel(tmp_path, tiny_model, capsys):
    # 2 m of cloud does not fit 64 pixels even at 10 mm per pixel, and there is no bin to crop to: the centre
    # 0.64 m is segmented at 10 mm pixels, and everything beyond the frame is background.
    points = np.random.default_rng(0).uniform([0, 0, 0], [2.0, 2.0, 0.1], (2000, 3)).astype(np.float32)
    np.save(tmp_path / "big.npy", points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "big.npy"), "--model", str(tiny_model), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["grid"]["pixel_size"] == 0.01 and "centre 0.64 m" in report["view"]
    labels = np.load(out / "labels.npy")
    x_min = report["grid"]["origin_xy"][0]  # the robust extent's corner; the frame keeps its middle 64 cells
    rows, cols = report["grid"]["shape"]
    (row_offset, col_offset) = report["framing"]["offset"]
    kept_x = x_min + 0.01 * (-col_offset + np.array([0, 63]))
    beyond = (points[:, 0] < kept_x[0] - 0.005) | (points[:, 0] > kept_x[1] + 0.005)
    assert beyond.sum() > 1000 and np.all(labels[beyond] == BACKGROUND)
    # Frame growth is for a roi: the whole view falls back to the same centre in the same 64 frame.
    out_grow = tmp_path / "out_grow"
    assert main(["segment", str(tmp_path / "big.npy"), "--model", str(tiny_model), "--out", str(out_grow),
                 "--grow-frame", "10", "128"]) == 0
    assert json.loads((out_grow / "report.json").read_text())["framing"]["frame_shape"] == [64, 64]
    assert np.array_equal(np.load(out_grow / "labels.npy"), labels)
    # Given as a roi, the 2 m are 201 cells at 10 mm: whole in a frame grown to 224 (the next multiple of 32).
    out_grown_roi = tmp_path / "out_grown_roi"
    assert main(["segment", str(tmp_path / "big.npy"), "--model", str(tiny_model), "--out", str(out_grown_roi),
                 "--roi", "0", "2", "0", "2", "--grow-frame", "10", "224"]) == 0
    grown = json.loads((out_grown_roi / "report.json").read_text())
    assert grown["framing"]["frame_shape"] == [224, 224] and grown["grid"]["pixel_size"] == 0.01
    assert grown["framing"]["offset"] == [11, 11] and grown["grid"]["shape"] == [201, 201]
    # A roi the user gives is kept as given: too large for the frame, it is refused, naming what segment has.
    capsys.readouterr()
    out_roi = tmp_path / "out_roi"
    assert main(["segment", str(tmp_path / "big.npy"), "--model", str(tiny_model), "--out", str(out_roi),
                 "--roi", "0", "2", "0", "2"]) == 2
    err = capsys.readouterr().err
    assert "does not fit" in err and "--roi or --cell" in err and "--frame-size" not in err
    assert not out_roi.exists()


def test_exported_onnx_model_segments_like_its_checkpoint(tmp_path, rule_model, boxes, capsys):
    pytest.importorskip("onnxruntime")
    onnx_path = tmp_path / "rule.onnx"
    assert main(["export", str(rule_model), "--onnx", str(onnx_path)]) == 0
    from_onnx = Segmenter.load(onnx_path, backend="onnx")(boxes.points)
    assert np.array_equal(from_onnx, boxes.labels)
    np.save(tmp_path / "scan.npy", boxes.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(onnx_path), "--backend", "torch",
                 "--out", str(out)]) == 2
    assert "use --backend onnx" in capsys.readouterr().err and not out.exists()
    for backend in (["--backend", "onnx"], []):  # the default, auto, runs an .onnx file with onnxruntime
        assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(onnx_path), *backend,
                     "--out", str(out)]) == 0
        assert np.array_equal(np.load(out / "labels.npy"), from_onnx)


def test_loading_and_segmenting_leave_torch_threads_alone(rule_model, boxes):
    before = torch.get_num_threads()
    wanted = 1 if before != 1 else 2
    segmenter = Segmenter.load(rule_model, num_threads=wanted)
    assert torch.get_num_threads() == before  # loading sets nothing process-wide
    assert np.array_equal(segmenter(boxes.points), boxes.labels)
    assert torch.get_num_threads() == before  # a call applies its own setting and restores the caller's
    with pytest.raises(InputError, match="number of threads must be a positive integer"):
        Segmenter.load(rule_model, num_threads=0)


# --- a bin interior limits the labels: --cell (measured once) and --localize (found in each scan) -----------

def _left_cell(x_max=0.045):
    """A Cell whose interior is x in [-5, x_max] mm over the whole scene: the large box inside, the small out."""
    from binseg.localization import Cell

    polygon = np.array([[-0.005, -0.005], [x_max, -0.005], [x_max, 0.085], [-0.005, 0.085]])
    return Cell(kind="bin", floor_plane=np.array([0.0, 0.0, 1.0, 0.0]), support_plane=None,
                inner_polygon_xy=polygon, floor_polygon_xy=polygon, rim_z=0.05, floor_z=0.0,
                roi=(0.0, 0.1, 0.0, 0.08))


def test_a_cell_makes_everything_outside_its_interior_background(rule_model, boxes):
    segmenter = Segmenter.load(rule_model, cell=_left_cell())
    result = segmenter.segment(boxes.points)
    inside = boxes.points[:, 0] < 0.045  # by hand: the polygon's x edge; the points lie on 2 mm steps
    assert np.array_equal(result.labels, np.where(inside, boxes.labels, BACKGROUND))
    assert result.labels[boxes.labels == WORKPIECE].any() and not result.labels[~inside].any()
    # The same cell cuts the grid mask: no workpiece cell right of the interior.
    x, _ = result.prepared.depth_map.grid.cell_centres()
    assert not result.cell_mask[:, x > 0.046].any() and result.cell_mask[:, x < 0.044].any()
    assert result.frame_mask.sum() == result.cell_mask.sum()


def test_segment_command_takes_a_cell_file_and_reports_it(tmp_path, rule_model, boxes):
    from binseg.localization import write_cell

    np.save(tmp_path / "scan.npy", boxes.points)
    cell_file = write_cell(tmp_path / "cell.json", _left_cell())
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(rule_model), "--out", str(out),
                 "--cell", str(cell_file)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["bin"]["source"] == "cell" and report["bin"]["roi"] == [0.0, 0.1, 0.0, 0.08]
    inside = boxes.points[:, 0] < 0.045
    assert np.array_equal(np.load(out / "labels.npy"), np.where(inside, boxes.labels, BACKGROUND))
    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay is not None and (overlay[..., 1] > overlay[..., 2] + 60).any()  # the green interior outline


def test_a_broken_cell_file_exits_2_naming_it(tmp_path, capsys, rule_model, boxes):
    np.save(tmp_path / "scan.npy", boxes.points)
    (tmp_path / "cell.json").write_text('{"version": 1, "kind": "bin"}')
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(rule_model), "--out", str(out),
                 "--cell", str(tmp_path / "cell.json")]) == 2
    error = capsys.readouterr().err.strip()
    assert "cell.json" in error and len(error.splitlines()) == 1 and not out.exists()


def test_localize_limits_labels_to_the_detected_interior(tmp_path):
    from dataclasses import replace

    from binseg.localization import detect_bin
    from binseg.localization.scenes import make_tote_scene, random_tote_scene

    points = make_tote_scene(random_tote_scene(3, num_parts=6))
    detection = detect_bin(points)
    assert detection.is_bin
    # The height rule on a frame that holds the whole view (a tote on a table, about 1.3 m across).
    model = save_height_rule_checkpoint(tmp_path / "rule256.pt", replace(PREPROCESS, frame_size=256,
                                                                           pixel_size_rule="auto"))
    result = Segmenter.load(model, localize=True).segment(points)
    assert result.region is not None and "localize" in result.timings_ms
    outside = ~detection.interior_mask(points)
    assert outside.any() and not result.labels[outside].any() and result.labels.any()
    # Without localizing, the same model labels the rim and what stands around the bin workpiece too.
    assert Segmenter.load(model).segment(points).labels[outside].any()


def test_localize_segments_a_scan_without_any_floor_whole(rule_model, boxes):
    # A box scene tilted on its side has no upward surface: detection finds nothing, the scan is segmented whole.
    from binseg.localization import detect_bin

    wall = boxes.points[:, [2, 0, 1]].copy()  # (x, y, z) -> (z, x, y): the floor becomes a vertical wall
    with pytest.raises(InputError):
        detect_bin(wall)
    localized = Segmenter.load(rule_model, localize=True, pixel_size_rule="auto").segment(wall)
    plain = Segmenter.load(rule_model, pixel_size_rule="auto").segment(wall)
    assert localized.region is None and np.array_equal(localized.labels, plain.labels)


def test_a_view_too_wide_for_the_frame_is_segmented_as_the_located_bin_and_its_surroundings(tmp_path):
    from binseg.config import WIDE_VIEW_MARGIN
    from binseg.localization import detect_bin
    from binseg.localization.scenes import make_tote_scene, random_tote_scene

    tote = make_tote_scene(random_tote_scene(3))
    # The cell floor around the tote out to 3 m: wider than a 256-pixel frame holds even at 10 mm.
    x, y = np.meshgrid(np.linspace(-1.5, 1.5, 301), np.linspace(-1.5, 1.5, 301))
    floor_z = float(np.nanmin(tote[:, 2])) - 0.05
    floor = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, floor_z)]).astype(np.float32)
    points = np.concatenate([tote, floor])
    model = save_height_rule_checkpoint(tmp_path / "rule.pt", PreprocessConfig(
        pixel_size=0.002, pixel_size_rule="auto", frame_size=256, fill_kernel=3))
    result = Segmenter.load(model).segment(points)
    assert "located bin" in result.view
    # The same as being given that roi: the detected interior's bounds grown by WIDE_VIEW_MARGIN.
    interior = detect_bin(points).inner_polygon_xy
    low, high = interior.min(axis=0) - WIDE_VIEW_MARGIN, interior.max(axis=0) + WIDE_VIEW_MARGIN
    roi = (low[0], high[0], low[1], high[1])
    given = Segmenter.load(model, roi=roi).segment(points)
    assert given.view == "roi" and np.array_equal(result.labels, given.labels)
    outside = ~((points[:, 0] >= roi[0]) & (points[:, 0] <= roi[1]) & (points[:, 1] >= roi[2]) & (points[:, 1] <= roi[3]))
    assert outside.sum() > 50_000 and np.all(result.labels[outside] == BACKGROUND)
    assert result.num_workpiece > 0


def test_a_model_that_recommends_localization_localizes_unless_told_not_to(tmp_path):
    from binseg.localization.scenes import make_tote_scene, random_tote_scene
    from height_rule import HYPER, height_rule_model

    points = make_tote_scene(random_tote_scene(3))
    config = PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=256, fill_kernel=3)
    plain = save_height_rule_checkpoint(tmp_path / "plain.pt", config)
    recommends = save_checkpoint(tmp_path / "loc.pt", height_rule_model(), arch="unet", hyper=HYPER,
                                 preprocess=config, meta={"localize": True})
    assert not Segmenter.load(plain).localize and Segmenter.load(plain, localize=True).localize
    assert Segmenter.load(recommends).localize and not Segmenter.load(recommends, localize=False).localize
    # The recommendation travels into an exported ONNX model too.
    from binseg.network.checkpoint import load_checkpoint
    from binseg.network.export import export_onnx

    onnx_path = export_onnx(load_checkpoint(recommends), tmp_path / "loc.onnx")
    assert Segmenter.load(onnx_path, backend="onnx").localize
    np.save(tmp_path / "tote.npy", points)
    reports = {}
    for flags in ([], ["--no-localize"]):
        out = tmp_path / f"out{len(flags)}"
        assert main(["segment", str(tmp_path / "tote.npy"), "--model", str(recommends), "--out", str(out), *flags]) == 0
        reports[len(flags)] = json.loads((out / "report.json").read_text())
    assert reports[0]["bin"]["kind"] == "bin" and reports[0]["view"] == "bin"
    assert reports[1]["bin"] is None and reports[1]["view"] == "whole view"


def test_a_floor_input_model_sees_heights_above_the_located_floor_with_or_without_localizing():
    from binseg.localization import locate_bin
    from binseg.localization.scenes import bin_truth, make_tote_scene, random_tote_scene

    scene = random_tote_scene(3, num_parts=6)
    points = make_tote_scene(scene)
    inputs = []

    def record(batch):  # a network that sees its input and calls everything background
        inputs.append(batch[0, 0].copy())
        return np.stack([np.ones_like(batch[:, 0]), np.zeros_like(batch[:, 0])], axis=1)

    config = PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=256, fill_kernel=3,
                              height_input="floor")
    results = {}
    for localize in (True, False):
        segmenter = Segmenter(record, config, info={}, backend="torch", localize=localize)
        results[localize] = segmenter.segment(points)
        assert "localize" in results[localize].timings_ms  # the floor input needs the floor either way
    located = locate_bin(points)
    for result, network_input in zip(results.values(), inputs):
        reference = result.prepared.height_reference
        assert reference["floor"] == "located"
        # The grid's frame is turned along the bin where the interior is imposed (Segmentation.turn).
        in_grid = (lambda plane: plane) if result.turn is None else result.turn.plane
        assert (result.turn is not None) == (result.region is not None)
        np.testing.assert_allclose(reference["floor_plane"], in_grid(located.floor_plane))
        # Independently: the scene's true floor plane, 0 at the floor cells, in 10 cm units elsewhere.
        a, b, c, d = in_grid(bin_truth(scene)["floor_plane"])
        grid, framing = result.prepared.depth_map.grid, result.prepared.framing
        xs, ys = grid.cell_centres()
        above_truth = (result.prepared.filled - (-(a * xs[None, :] + b * ys[:, None] + d) / c)) / 0.1
        observed = framing.from_frame(network_input)
        inside = framing.from_frame(result.prepared.is_grid)
        assert np.abs(observed - above_truth)[inside].max() < 0.03  # within 3 mm of the truth everywhere
    # The same scene 0.7 m higher gives the same input: the floor is 0 wherever the bin stands.
    lifted = points + np.float32([0, 0, 0.7])
    Segmenter(record, config, info={}, backend="torch", localize=True).segment(lifted)
    np.testing.assert_allclose(inputs[-1], inputs[0], atol=2e-3)


def test_segment_notes_a_scan_with_no_bin_or_an_unsure_one_and_names_binseg_cell(tmp_path, tiny_model, capsys):
    from binseg.localization.scenes import ToteScene, make_tote_scene
    from binseg.localization.bin import SECOND_TRY_CONFIDENCE
    from binseg.segment import detection_note

    flat = make_tote_scene(ToteScene(has_bin=False, num_parts=8, table_half_xy=(0.4, 0.3), spacing=0.006, seed=5))
    tote = make_tote_scene(ToteScene(num_parts=4, spacing=0.006, hole_fraction=0.0, seed=3))
    np.save(tmp_path / "flat.npy", flat)
    np.save(tmp_path / "tote.npy", tote)
    assert main(["segment", str(tmp_path / "flat.npy"), "--model", str(tiny_model), "--localize",
                 "--out", str(tmp_path / "f")]) == 0
    err = capsys.readouterr().err
    assert "no bin found" in err and "binseg cell --empty" in err and "--cell cell.json" in err
    assert main(["segment", str(tmp_path / "tote.npy"), "--model", str(tiny_model), "--localize",
                 "--out", str(tmp_path / "t")]) == 0
    report = json.loads((tmp_path / "t" / "report.json").read_text())
    assert report["bin"]["confidence"] >= SECOND_TRY_CONFIDENCE and "note" not in capsys.readouterr().err
    # Not localizing, the command has nothing to say of the bin.
    assert main(["segment", str(tmp_path / "flat.npy"), "--model", str(tiny_model), "--no-localize",
                 "--out", str(tmp_path / "n")]) == 0
    assert "note" not in capsys.readouterr().err
    # An unsure detection is noted with its confidence; a cell's or a tracked bin's is not.
    unsure = dict(report, bin=dict(report["bin"], confidence=0.23))
    assert "unsure (confidence 0.23)" in detection_note(unsure)
    assert detection_note(dict(report, bin=dict(unsure["bin"], source="cell"))) is None
    assert detection_note(dict(report, bin=dict(unsure["bin"], source="tracked"))) is None


def test_a_wide_view_with_no_bin_is_framed_where_the_camera_looks(tmp_path):
    """No bin in view, and a view so wide (a 2.4 m floor, as a long-range sensor sees the room) that the whole of it
    would take 10 mm pixels: the 1.008 m around the view centre is framed at 4 mm instead. The boxes there are
    workpiece (the height rule), the box 1 m off is outside the grid and background. A 0.8 m view is framed whole
    as before."""
    from dataclasses import replace

    from binseg.segment import CENTRE_PIXEL

    model = save_height_rule_checkpoint(tmp_path / "rule256.pt", replace(PREPROCESS, frame_size=256,
                                                                           pixel_size_rule="auto"))
    segmenter = Segmenter.load(model, localize=True, track_bin=False)

    def floor_with_boxes(half: float, boxes) -> tuple[np.ndarray, np.ndarray]:
        xs = np.arange(-half, half, 0.004)
        x, y = np.meshgrid(xs, xs)
        z = np.zeros_like(x)
        truth = np.zeros(x.shape, bool)
        for cx, cy in boxes:
            on = (np.abs(x - cx) < 0.05) & (np.abs(y - cy) < 0.05)
            z[on], truth[on] = 0.1, True
        return np.column_stack([x.ravel(), y.ravel(), z.ravel()]).astype(np.float32), truth.ravel()

    points, truth = floor_with_boxes(1.2, [(0.0, 0.0), (0.2, -0.15), (1.0, 1.0)])
    result = segmenter.segment(points)
    assert result.region is None and result.view.startswith("the 1.008 m around where the camera looks")
    assert result.prepared.depth_map.grid.pixel_size == CENTRE_PIXEL
    near = (np.abs(points[:, 0]) < 0.4) & (np.abs(points[:, 1]) < 0.4)
    # The boxes' edge cells straddle box and floor (4 mm points on a 4 mm grid): the rest agrees with the truth.
    assert np.mean((result.labels[near] == WORKPIECE) == truth[near]) > 0.98
    centres = (np.abs(points[:, 0]) < 0.04) & (np.abs(points[:, 1]) < 0.04)
    assert np.all(result.labels[centres] == WORKPIECE)
    far_box = truth & (points[:, 0] > 0.9)
    assert far_box.any() and not result.labels[far_box].any() and result.num_outside > 0
    small, _ = floor_with_boxes(0.4, [(0.0, 0.0)])
    assert segmenter.segment(small).view == "whole view"
