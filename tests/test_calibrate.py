"""The decision margin (pipeline.logits_to_frame_mask, Segmenter, `binseg calibrate`) against hand-computed
answers: the height-rule stand-in model (tests/height_rule.py) has workpiece minus background logit = the
cell's standardized height, so a margin m calls workpiece exactly the cells whose standardized height is
above m; on a floor with a tall and a low box, the margins between the boxes' standardized heights keep the
tall box only."""

import importlib.util
import json

import numpy as np
import pytest

pytest.importorskip("torch")

from binseg._checks import InputError  # noqa: E402
from binseg.cli import main  # noqa: E402
from binseg.evaluation.calibrate import MARGINS, calibrate_margin, point_margins  # noqa: E402
from binseg.io import layout  # noqa: E402
from binseg.network.checkpoint import load_checkpoint  # noqa: E402
from binseg.pipeline import logits_to_frame_mask  # noqa: E402
from binseg.segment import Segmenter  # noqa: E402
from binseg.training.dataset import ScanSource  # noqa: E402
from binseg.io.layout import Scan  # noqa: E402
from binseg.types import BACKGROUND, WORKPIECE, PointCloud  # noqa: E402
from height_rule import PIXEL, box_scene, save_height_rule_checkpoint  # noqa: E402

TALL, LOW = (0.010, 0.040, 0.050, 0.076), (0.060, 0.084, 0.010, 0.030)


def _two_box_scene():
    """box_scene's floor and cells with a 20 mm box (TALL) and a 6 mm one (LOW); truth: the tall box only."""
    cloud = box_scene(boxes=(TALL, LOW))
    x, y = cloud.points[:, 0], cloud.points[:, 1]
    on_low = (x >= LOW[0]) & (x <= LOW[1]) & (y >= LOW[2]) & (y <= LOW[3])
    points = cloud.points.copy()
    points[on_low, 2] = 0.006
    labels = np.where(on_low, BACKGROUND, cloud.labels).astype(np.uint8)
    return PointCloud(points, labels=labels), on_low


def _standardized(z: np.ndarray) -> np.ndarray:
    """Independent of binseg: one point per cell and no holes, so the grid's mean and std are the points'."""
    z = z.astype(np.float64)
    return (z - z.mean()) / z.std()


@pytest.fixture(scope="module")
def rule_model(tmp_path_factory):
    return save_height_rule_checkpoint(tmp_path_factory.mktemp("rule") / "rule.pt")


def test_the_margin_rule_by_hand():
    logits = np.zeros((2, 1, 4), np.float32)
    logits[WORKPIECE, 0] = [-0.5, 0.5, 1.0, 1.5]
    assert logits_to_frame_mask(logits).tolist() == [[False, True, True, True]]
    assert logits_to_frame_mask(logits, 1.0).tolist() == [[False, False, False, True]]  # strictly more than m
    assert logits_to_frame_mask(logits, -1.0).tolist() == [[True, True, True, True]]


def test_segmenter_margin_moves_the_height_threshold(rule_model):
    cloud, on_low = _two_box_scene()
    value = _standardized(cloud.points[:, 2])
    low_value, tall_value = value[on_low][0], value[cloud.labels == WORKPIECE][0]
    assert 0 < low_value < tall_value  # both boxes stand above the mean height
    for margin in (0.0, (low_value + tall_value) / 2, tall_value + 0.1):
        labels = Segmenter.load(rule_model, decision_margin=margin)(cloud.points)
        assert np.array_equal(labels == WORKPIECE, value > margin), margin
    # The default is the model's own margin (meta), and 0 for a model without one.
    assert Segmenter.load(rule_model).decision_margin == 0.0


def test_point_margins_give_segment_labels_at_every_margin(rule_model):
    cloud, _ = _two_box_scene()

    class LeftHalf:  # a region: the grid covers roi, the interior is x < 0.05
        roi = (0.0, 0.1, 0.0, 0.08)
        floor_plane = None

        @staticmethod
        def interior_mask(points):
            return np.asarray(points)[:, 0] < 0.05

    for region in (None, LeftHalf()):
        segmenter = Segmenter.load(rule_model, decision_margin=0.0, refine_edges=False)
        segmenter.cell = region
        eligible, difference = point_margins(segmenter, cloud)
        for margin in (-1.0, 0.0, 0.5, 1.0, 2.0):
            segmenter.decision_margin = margin
            expected = segmenter(cloud.points)
            assert np.array_equal(eligible & (difference > margin), expected == WORKPIECE), (region, margin)
        if region is not None:
            assert not eligible[cloud.points[:, 0] >= 0.05].any()


def test_labels_at_margins_are_segment_labels_with_and_without_edge_refinement(rule_model):
    from binseg.evaluation.calibrate import labels_at_margins

    # A second sample of the scene shifted by 0.6 cells: the boxes' edge cells then hold floor points too,
    # which the refinement moves, so the two rules give different labels.
    single, _ = _two_box_scene()
    points = np.concatenate([single.points, single.points + np.float32([0.6 * PIXEL, 0.6 * PIXEL, 0.0])])
    cloud = PointCloud(points, labels=np.concatenate([single.labels, single.labels]))
    margins = (-1.0, 0.0, 0.5, 1.0, 2.0)
    swept = {}
    for refine in (True, False):
        segmenter = Segmenter.load(rule_model, decision_margin=0.0, refine_edges=refine)
        swept[refine] = list(labels_at_margins(segmenter, cloud, margins))
        for margin, labels in zip(margins, swept[refine]):
            segmenter.decision_margin = margin
            assert np.array_equal(labels, segmenter(cloud.points)), (refine, margin)
    assert any(not np.array_equal(a, b) for a, b in zip(swept[True], swept[False]))


def test_calibration_picks_the_smallest_margin_between_the_boxes(rule_model, tmp_path):
    cloud, on_low = _two_box_scene()
    value = _standardized(cloud.points[:, 2])
    low_value, tall_value = value[on_low][0], value[cloud.labels == WORKPIECE][0]
    expected = min(m for m in MARGINS if low_value <= m < tall_value)  # every such margin is exact (IoU 1)
    scan = Scan(name="two_boxes", points=cloud.points, labels=cloud.labels, meta={})
    source = ScanSource("set/two_boxes", "id", lambda: scan)
    calibration = calibrate_margin(Segmenter.load(rule_model, decision_margin=0.0), [source])
    assert calibration.margin == expected
    best = dict((m, miou) for m, miou, _ in calibration.table)
    assert best[expected] == pytest.approx(1.0) and best[0.0] < 1.0  # argmax also calls the low box workpiece

    # The command: every scan of a dataset (the rule model records no validation split), written atomically.
    data = tmp_path / "data"
    layout.write_dataset_info(data, {"source": "test"})
    layout.write_scan(data, 0, scan)
    out = tmp_path / "calibrated.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out)]) == 2  # no split
    assert not out.exists()
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out), "--all-scans",
                 "--no-progress"]) == 0
    loaded = load_checkpoint(out)
    assert loaded.meta["decision_margin"] == expected and loaded.meta["calibration"]["num_scans"] == 1
    assert Segmenter.load(out).decision_margin == expected
    assert np.array_equal(Segmenter.load(out)(cloud.points), cloud.labels)
    npy = tmp_path / "scan.npy"
    np.save(npy, cloud.points)
    assert main(["segment", str(npy), "--model", str(out), "--out", str(tmp_path / "seg")]) == 0
    report = json.loads((tmp_path / "seg" / "report.json").read_text())
    assert report["model"]["decision_margin"] == expected
    assert report["counts"]["workpiece_points"] == int((cloud.labels == WORKPIECE).sum())
    assert main(["segment", str(npy), "--model", str(out), "--out", str(tmp_path / "seg0"),
                 "--decision-margin", "0"]) == 0  # argmax: the low box too
    report = json.loads((tmp_path / "seg0" / "report.json").read_text())
    assert report["model"]["decision_margin"] == 0.0
    assert report["counts"]["workpiece_points"] > int((cloud.labels == WORKPIECE).sum())


def test_calibrate_sets_the_frame_the_model_runs_on(rule_model, tmp_path, capsys):
    # --frame-size: the checkpoint then runs on frames of that side, in torch and onnx alike, and its margin was
    # measured at it; a side that is no multiple of 32 is refused before anything is written.
    cloud, _ = _two_box_scene()
    data = tmp_path / "data"
    layout.write_dataset_info(data, {"source": "test"})
    layout.write_scan(data, 0, Scan(name="two_boxes", points=cloud.points, labels=cloud.labels, meta={}))
    base = load_checkpoint(rule_model).preprocess.frame_size
    out = tmp_path / "framed.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out), "--all-scans",
                 "--frame-size", str(base + 32), "--no-progress"]) == 0
    assert load_checkpoint(out).preprocess.frame_size == base + 32
    backends = ("torch", "onnx") if importlib.util.find_spec("onnxruntime") else ("torch",)
    for backend in backends:
        result = Segmenter.load(out, backend=backend).segment(cloud.points)
        assert result.frame_mask.shape == (base + 32, base + 32), backend
        assert np.array_equal(result.labels, cloud.labels), backend
    bad = tmp_path / "bad.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(bad), "--all-scans",
                 "--frame-size", "50", "--no-progress"]) == 2
    assert "frame size" in capsys.readouterr().err and not bad.exists()


def test_calibrate_records_frame_growth_and_a_kept_margin(rule_model, tmp_path, capsys):
    # A 0.2 m roi is 101 cells at the rule model's fixed 2 mm: its 64-pixel frame crops 18 + 19 columns (their
    # boxes lost). With growth up to 128 a 64 x 128 frame holds its 41 x 101 cells and every label comes back; --margins 0.25 keeps
    # that margin (the only candidate) and records it. (Frames grow for a roi: the located bin, a cell, --roi.)
    boxes = ((0.004, 0.020, 0.010, 0.030), (0.090, 0.110, 0.040, 0.060), (0.180, 0.196, 0.020, 0.050))
    cloud = box_scene(size=(0.200, 0.080), boxes=boxes)
    data = tmp_path / "data"
    layout.write_dataset_info(data, {"source": "test"})
    layout.write_scan(data, 0, Scan(name="wide", points=cloud.points, labels=cloud.labels, meta={}))
    roi = (0.0, 0.2, 0.0, 0.08)
    cropped = Segmenter.load(rule_model, roi=roi).segment(cloud.points)
    assert cropped.frame_mask.shape == (64, 64) and not np.array_equal(cropped.labels, cloud.labels)
    out = tmp_path / "grown.pt"
    assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(out), "--all-scans",
                 "--grow-frame", "2", "128", "--margins", "0.25", "--no-progress"]) == 0
    loaded = load_checkpoint(out)
    assert (loaded.preprocess.max_pixel_size, loaded.preprocess.max_frame_size) == (0.002, 128)
    assert loaded.meta["decision_margin"] == 0.25 and [row["margin"] for row in loaded.meta["calibration"]["table"]] == [0.25]
    backends = ("torch", "onnx") if importlib.util.find_spec("onnxruntime") else ("torch",)
    for backend in backends:
        result = Segmenter.load(out, backend=backend, roi=roi).segment(cloud.points)
        assert result.frame_mask.shape == (64, 128), backend
        assert np.array_equal(result.labels, cloud.labels), backend
    # The same growth given at run time (segment --grow-frame) to the model without it: the same labels.
    npy = tmp_path / "wide.npy"
    np.save(npy, cloud.points)
    assert main(["segment", str(npy), "--model", str(rule_model), "--roi", "0", "0.2", "0", "0.08",
                 "--grow-frame", "2", "128", "--out", str(tmp_path / "seg")]) == 0
    report = json.loads((tmp_path / "seg" / "report.json").read_text())
    assert report["counts"]["workpiece_points"] == int((cloud.labels == WORKPIECE).sum())
    bad = tmp_path / "bad.pt"
    for grow in (["2", "100"], ["two", "128"]):
        assert main(["calibrate", "--model", str(rule_model), "--data", str(data), "--out", str(bad), "--all-scans",
                     "--grow-frame", *grow, "--no-progress"]) == 2
        assert not bad.exists()
    errors = capsys.readouterr().err
    assert "not a multiple of 32" in errors and "--grow-frame takes a pixel size in mm" in errors


def test_bad_margins_are_refused(rule_model, capsys):
    for margin in (float("nan"), 50.0, "1"):
        with pytest.raises(InputError, match="decision margin must be a number"):
            Segmenter.load(rule_model, decision_margin=margin)
    with pytest.raises(InputError, match="at least one labelled scan"):
        calibrate_margin(Segmenter.load(rule_model), [])
    assert main(["calibrate", "--model", "model.onnx", "--data", ".", "--out", "x.pt"]) == 2
    assert "calibrate the .pt checkpoint" in capsys.readouterr().err


def test_export_carries_the_margin(rule_model, tmp_path):
    pytest.importorskip("onnxruntime")
    from binseg.evaluation.calibrate import Calibration, write_calibrated
    from binseg.network.export import export_onnx

    calibrated = write_calibrated(load_checkpoint(rule_model), Calibration(0.75, ((0.75, 1.0, 1.0),), 1, ("a",)),
                                  tmp_path / "m.pt")
    onnx_path = export_onnx(load_checkpoint(calibrated), tmp_path / "m.onnx")
    assert Segmenter.load(onnx_path, backend="onnx").decision_margin == 0.75
    assert json.loads(json.dumps(load_checkpoint(calibrated).meta["calibration"]))["margin"] == 0.75


def test_validation_scans_are_found_again_only_in_the_training_data(rule_model, tmp_path):
    from dataclasses import replace

    from binseg.evaluation.calibrate import validation_sources

    cloud, _ = _two_box_scene()
    folders = []
    for name in ("a", "b"):
        folders.append(tmp_path / name)
        layout.write_dataset_info(folders[-1], {"source": "test"})
        for k in range(3):
            layout.write_scan(folders[-1], k, Scan(name=f"{k:06d}", points=cloud.points, labels=cloud.labels))
    # Seed 0 over the six scans a/0..2, b/0..2: numpy's permutation picks these two (listed by hand).
    chosen = sorted(np.random.default_rng(0).permutation(6)[:2].tolist())
    keys = [f"{'ab'[i // 3]}/{i % 3:06d}" for i in chosen]
    loaded = replace(load_checkpoint(rule_model), meta={"training": {
        "config": {"seed": 0, "val_fraction": 1 / 3, "split_file": None}, "val_scans": keys}})
    assert [s.key for s in validation_sources(loaded, folders)] == keys
    with pytest.raises(InputError, match="does not hold the validation scans"):
        validation_sources(loaded, folders[::-1])
    with pytest.raises(InputError, match="records no validation split"):
        validation_sources(load_checkpoint(rule_model), folders)
