"""Evaluation reports and the train / export / evaluate commands, on tiny toy datasets."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from binseg.cli import main  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.evaluation.metrics import confusion_matrix, mean_iou  # noqa: E402
from binseg.evaluation.report import evaluate_model, report_paths, write_report  # noqa: E402
from binseg.io.layout import Scan, write_dataset_info, write_scan  # noqa: E402
from binseg.network.build import create_model  # noqa: E402
from binseg.network.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from binseg.network.predict import predict_mask  # noqa: E402
from binseg.pipeline import preprocess  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402
from binseg.types import PointCloud  # noqa: E402

torch.set_num_threads(2)
PREPROCESS = PreprocessConfig(frame_size=64, pixel_size_rule="fixed")
HYPER = {"base_channels": 4, "levels": 2}


def _toy(folder, count, labels=True):
    write_dataset_info(folder, {"name": folder.name, "source": "sim"})
    for index in range(count):
        cloud = make_toy_scene(seed=index, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003,
                               num_parts=3, part_size=(0.016, 0.01), dropout=0.1)
        write_scan(folder, index, Scan(points=cloud.points, labels=cloud.labels if labels else None,
                                       meta={"label_source": "sim"}))
    return folder


@pytest.fixture
def model_file(tmp_path):
    torch.manual_seed(0)
    model = create_model("unet", **HYPER)
    return save_checkpoint(tmp_path / "model.pt", model, arch="unet", hyper=HYPER, preprocess=PREPROCESS)


def test_report_equals_an_independent_recount(tmp_path, model_file):
    data = _toy(tmp_path / "toy", 3)
    loaded = load_checkpoint(model_file)
    report, worst = evaluate_model(loaded, [data], num_worst=2, progress=False)
    total = np.zeros((2, 2), np.int64)
    for index in range(3):
        cloud = make_toy_scene(seed=index, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003,
                               num_parts=3, part_size=(0.016, 0.01), dropout=0.1)
        prepared = preprocess(PointCloud(cloud.points, labels=cloud.labels), PREPROCESS)
        total += confusion_matrix(predict_mask(loaded.model, prepared.network_input), prepared.frame_labels)
    assert report["confusion"] == total.tolist()
    assert report["mean_iou"] == pytest.approx(mean_iou(total))
    assert report["num_scans"] == 3 and len(report["per_scan"]) == 3
    for key in ("pixel_accuracy", "mean_pixel_accuracy", "iou", "mean_iou", "point_mean_iou", "ms_per_scan"):
        assert key in report
    assert len(worst) == 2
    scores = {s["scan"]: s["point_mean_iou"] for s in report["per_scan"]}
    assert [w[0] for w in worst] == sorted(scores, key=scores.get)[:2]  # the two lowest, worst first
    assert worst[0][2].ndim == 3 and worst[0][2].dtype == np.uint8
    json_path, md_path = write_report(tmp_path / "report", report, worst)
    assert json.loads(json_path.read_text())["worst_pictures"][0].startswith("report_worst/")
    assert "| mean IoU (paper) |" in md_path.read_text()
    assert report_paths(tmp_path / "r.json")[1] == tmp_path / "r.md"


def test_evaluate_command_writes_the_report(tmp_path, model_file, capsys):
    data = _toy(tmp_path / "toy", 2)
    assert main(["evaluate", "--model", str(model_file), "--data", str(data), "--out", str(tmp_path / "ev"),
                 "--no-progress"]) == 0
    report = json.loads((tmp_path / "ev.json").read_text())
    assert report["num_scans"] == 2 and (tmp_path / "ev.md").is_file()
    assert len(list((tmp_path / "ev_worst").glob("*.png"))) == 2
    assert "mean IoU" in capsys.readouterr().out


def test_evaluate_bad_input_exits_2_and_writes_nothing(tmp_path, model_file, capsys):
    unlabelled = _toy(tmp_path / "unlabelled", 1, labels=False)
    out = tmp_path / "ev"
    base = ["evaluate", "--model", str(model_file), "--out", str(out), "--no-progress", "--data"]
    assert main(base + [str(unlabelled)]) == 2
    assert "has no labels" in capsys.readouterr().err
    assert main(base + [str(tmp_path / "missing")]) == 2
    empty = tmp_path / "empty"
    write_dataset_info(empty, {"name": "empty"})
    assert main(base + [str(empty)]) == 2
    assert "holds no complete scan" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert main(["evaluate", "--model", str(tmp_path / "junk.pt"), "--data", str(unlabelled), "--out", str(out)]) == 2
    assert "not a readable binseg checkpoint" in capsys.readouterr().err
    assert not list(tmp_path.glob("ev*"))


def test_train_and_export_commands(tmp_path, capsys):
    pytest.importorskip("lightning")
    data = _toy(tmp_path / "toy", 4)
    run = tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), "--base-channels", "4", "--hyper", "levels=2",
                 "--frame-size", "64", "--pixel-size", "1", "--pixel-size-rule", "fixed", "--epochs", "1",
                 "--batch-size", "2", "--lr", "1e-3", "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    loaded = load_checkpoint(run / "best.pt")
    assert loaded.hyper["base_channels"] == 4 and loaded.preprocess == PREPROCESS
    assert loaded.meta["training"]["config"]["learning_rate"] == 1e-3
    assert main(["export", str(run / "best.pt"), "--onnx", str(tmp_path / "m.onnx")]) == 0
    assert (tmp_path / "m.onnx").is_file() and "max |onnxruntime - torch|" in capsys.readouterr().out
    assert main(["export", str(run / "best.pt")]) == 2
    assert main(["train", str(data), "--out", str(run), "--arch", "unet", "--hyper", "width=3"]) == 2
    assert "unknown hyperparameter 'width'" in capsys.readouterr().err


def test_evaluate_runs_on_the_real_phoxi_scans(phoxi_dir, model_file):
    loaded = load_checkpoint(model_file)
    real = PreprocessConfig(frame_size=96, pixel_size=0.01, pixel_size_rule="auto")
    loaded = type(loaded)(model=loaded.model, arch=loaded.arch, hyper=loaded.hyper, preprocess=real)
    report, _ = evaluate_model(loaded, [phoxi_dir], num_worst=0, progress=False)
    assert report["num_scans"] == 3 and 0 <= report["point_mean_iou"] <= 1


def test_evaluate_point_figures_equal_those_of_segment_labels(tmp_path):
    """`evaluate` and `segment` share one inference path: evaluate's point confusion is the one computed from
    the labels.npy that `segment` writes for the same scans (with a model that makes errors: the height rule
    labels the bin walls workpiece)."""
    from height_rule import save_height_rule_checkpoint

    from binseg.evaluation.metrics import summarize_confusion

    rule = save_height_rule_checkpoint(tmp_path / "rule.pt", PreprocessConfig(pixel_size=0.002, frame_size=64,
                                                                              pixel_size_rule="auto", fill_kernel=3))
    data = _toy(tmp_path / "toy", 3)
    assert main(["evaluate", "--model", str(rule), "--data", str(data), "--out", str(tmp_path / "ev"),
                 "--no-progress"]) == 0
    report = json.loads((tmp_path / "ev.json").read_text())
    total = np.zeros((2, 2), np.int64)
    for index, scan_report in enumerate(report["per_scan"]):
        scan = data / "scans" / f"{index:06d}" / "cloud.npz"
        out = tmp_path / f"seg{index}"
        assert main(["segment", str(scan), "--model", str(rule), "--out", str(out)]) == 0
        labels = np.load(out / "labels.npy")
        with np.load(scan) as archive:
            truth, points = archive["labels"], archive["points"]
        truth = np.where(np.isfinite(points).all(axis=1), truth, 255)
        confusion = confusion_matrix(labels, truth)
        assert scan_report["point_mean_iou"] == pytest.approx(summarize_confusion(confusion)["mean_iou"])
        total += confusion
    assert report["point_confusion"] == total.tolist()
    assert report["point_mean_iou"] == pytest.approx(mean_iou(total))
    assert 0.3 < report["point_mean_iou"] < 0.95  # the walls are wrong: a figure that can tell bugs apart
    assert report["point_confusion"] != report["confusion"]  # points are not pixels
