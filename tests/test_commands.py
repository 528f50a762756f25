"""`binseg project` end to end on files, and its bad-input contract: exit 2, one clear line, no output."""

import json

import cv2
import numpy as np
import pytest

from binseg.cli import main
from binseg.synthetic import make_toy_scene


def test_project_writes_depth_preview_and_json(tmp_path):
    cloud = make_toy_scene(seed=1, bin_size=(0.1, 0.08), num_parts=2, part_size=(0.03, 0.02), spacing=0.001)
    np.save(tmp_path / "scene.npy", cloud.points)
    out = tmp_path / "out"
    assert main(["project", str(tmp_path / "scene.npy"), "--out", str(out), "--frame-size", "128",
                 "--fill-kernel", "3"]) == 0
    record = json.loads((out / "projection.json").read_text())
    rows, cols = record["grid"]["shape"]
    span = cloud.points.max(axis=0) - cloud.points.min(axis=0)
    assert (rows, cols) == (int(span[1] / 0.001 + 0.5) + 1, int(span[0] / 0.001 + 0.5) + 1)
    assert record["framing"]["offset"] == [(128 - 81) // 2, (128 - 101) // 2]
    assert record["num_points"] == cloud.num_points
    depth = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (rows, cols) and depth.min() >= 1
    scale, offset = record["depth_png"]["depth_scale_m"], record["depth_png"]["z_offset_m"]
    heights = offset + (depth.astype(float) - 1) * scale
    assert heights.max() == pytest.approx(np.nanmax(cloud.points[:, 2]), abs=scale)
    assert cv2.imread(str(out / "preview.png")).shape[0] == rows
    assert np.load(out / "frame.npy").shape == (128, 128)


@pytest.mark.parametrize("make_input, extra, message", [
    (lambda d: np.save(d / "in.npy", np.full((4, 3), np.nan)), [], "no valid points"),
    (lambda d: np.save(d / "in.npy", np.zeros((0, 3))), [], "has no points"),
    (lambda d: np.save(d / "in.npy", np.zeros((3, 3, 3, 3))), [], "must hold an (N, 3) or (H, W, 3)"),
    (lambda d: (d / "in.obj").write_text("v 0 0 0"), [], "unknown point-cloud file type"),
    (lambda d: np.save(d / "in.npy", np.ones((5, 3))), ["--frame-size", "100"], "not a multiple of 32"),
    (lambda d: np.save(d / "in.npy", np.ones((5, 3))), ["--fill-kernel", "4"], "odd integer"),
    (lambda d: np.save(d / "in.npy", np.ones((5, 3))), ["--pixel-size", "big"], "--pixel-size must be"),
])
def test_bad_input_exits_2_without_output(tmp_path, capsys, make_input, extra, message):
    make_input(tmp_path)
    source = next(p for p in tmp_path.iterdir() if p.name.startswith("in."))
    out = tmp_path / "out"
    assert main(["project", str(source), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_missing_file_and_mismatched_intrinsics(tmp_path, capsys):
    assert main(["project", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "o")]) == 2
    assert "input cloud not found" in capsys.readouterr().err
    np.save(tmp_path / "depth.npy", np.ones((4, 6), np.float32))
    (tmp_path / "K.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 5, "height": 4}))
    assert main(["project", str(tmp_path / "depth.npy"), "--intrinsics", str(tmp_path / "K.json"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "does not match the depth image 6x4" in capsys.readouterr().err
    singular = np.zeros((4, 4))
    np.save(tmp_path / "T.npy", singular)
    assert main(["project", str(tmp_path / "depth.npy"), "--extrinsics", str(tmp_path / "T.npy"),
                 "--intrinsics", str(tmp_path / "K.json"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
