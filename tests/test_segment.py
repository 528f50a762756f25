"""Segmenter and `binseg segment`: labels in input order, NaN handling, organized shapes, both backends,
bad models. A tiny random-weight U-Net stands in for a trained model here (test_default_model.py checks
the shipped weights)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from binseg.cli import main  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.network.build import create_model  # noqa: E402
from binseg.network.checkpoint import save_checkpoint  # noqa: E402
from binseg.segment import Segmenter  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402
from binseg.types import BACKGROUND  # noqa: E402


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


def test_labels_follow_shuffled_input(tiny_model, scene):
    segmenter = Segmenter.load(tiny_model)
    labels = segmenter(scene.points)
    assert labels.shape == (scene.num_points,) and labels.dtype == np.uint8
    order = np.random.default_rng(0).permutation(scene.num_points)
    assert np.array_equal(segmenter(scene.points[order]), labels[order])


def test_nan_points_are_background_and_counted(tiny_model, scene):
    points = scene.points.copy()
    points[::7] = np.nan
    result = Segmenter.load(tiny_model).segment(points)
    assert result.num_missing == len(points[::7])
    assert (result.labels[::7] == BACKGROUND).all()
    # Every other point carries its cell's predicted label.
    cells = result.prepared.depth_map.point_cell
    valid = cells >= 0
    assert np.array_equal(result.labels[valid], result.cell_mask.ravel()[cells[valid]].astype(np.uint8))


def test_organized_cloud_keeps_its_shape(tiny_model, scene):
    points = np.full((60, 80, 3), np.nan, np.float32)
    points.reshape(-1, 3)[: scene.num_points] = scene.points[: 60 * 80]
    labels = Segmenter.load(tiny_model)(points)
    assert labels.shape == (60, 80)


def test_torch_and_onnx_backends_agree(tiny_model, scene):
    pytest.importorskip("onnxruntime")
    torch_labels = Segmenter.load(tiny_model, backend="torch")(scene.points)
    onnx_labels = Segmenter.load(tiny_model, backend="onnx")(scene.points)
    assert (torch_labels == onnx_labels).mean() > 0.999


def test_segment_command_writes_every_output(tmp_path, tiny_model, scene):
    np.save(tmp_path / "scan.npy", scene.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(tiny_model), "--out", str(out)]) == 0
    names = {"workpiece.ply", "background.ply", "labels.npy", "mask.png", "overlay.png", "report.json"}
    assert names <= {p.name for p in out.iterdir()}
    report = json.loads((out / "report.json").read_text())
    labels = np.load(out / "labels.npy")
    assert labels.shape == (scene.num_points,)
    assert report["counts"]["workpiece_points"] == int((labels == 1).sum())
    assert set(report["timings_ms"]) >= {"load", "project", "fill", "network", "back_map", "write", "total"}
    from binseg.io.clouds import read_cloud

    assert read_cloud(out / "workpiece.ply").num_points == int((labels == 1).sum())


def test_several_inputs_get_one_folder_each(tmp_path, tiny_model, scene):
    for name in ("a", "b"):
        np.save(tmp_path / f"{name}.npy", scene.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "*.npy"), "--model", str(tiny_model), "--out", str(out)]) == 0
    assert (out / "a" / "labels.npy").is_file() and (out / "b" / "report.json").is_file()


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


def test_bin_too_large_for_the_frame(tmp_path, tiny_model, capsys):
    # 2 m of cloud does not fit 64 pixels even at 10 mm per pixel.
    points = np.random.default_rng(0).uniform([0, 0, 0], [2.0, 2.0, 0.1], (2000, 3)).astype(np.float32)
    np.save(tmp_path / "big.npy", points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "big.npy"), "--model", str(tiny_model), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "does not fit" in err and "frame is 64 pixels" in err
    assert not out.exists()


def test_exported_onnx_model_segments_like_its_checkpoint(tmp_path, tiny_model, scene, capsys):
    pytest.importorskip("onnxruntime")
    onnx_path = tmp_path / "tiny.onnx"
    assert main(["export", str(tiny_model), "--onnx", str(onnx_path)]) == 0
    from_onnx = Segmenter.load(onnx_path, backend="onnx")(scene.points)
    assert (from_onnx == Segmenter.load(tiny_model)(scene.points)).mean() > 0.999
    np.save(tmp_path / "scan.npy", scene.points)
    out = tmp_path / "out"
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(onnx_path), "--out", str(out)]) == 2
    assert "use --backend onnx" in capsys.readouterr().err and not out.exists()
    assert main(["segment", str(tmp_path / "scan.npy"), "--model", str(onnx_path), "--backend", "onnx",
                 "--out", str(out)]) == 0
    assert np.array_equal(np.load(out / "labels.npy"), from_onnx)
