"""Bad input to every subcommand, as a careless or hostile user gives it (#14): each case runs through
binseg.cli.main in-process and must exit 2 with ONE stderr line "binseg <command>: error: ..." that names
the input and says what is expected, no traceback, and nothing written to --out.

A case is (command line, a fragment the message must hold). Paths in the command line are written with
placeholders filled from the `files` fixture: {cloud} a good tiny cloud, {out} the --out of the case, ...
"""

from __future__ import annotations

import json
import re
import shlex

import numpy as np
import pytest

from binseg.cli import main


#: (id, command line, fragment of the message (regex)). {out} never exists before the case runs.
CASES = [
    # --- project: every cloud file format, camera file and preprocessing option ------------------------------
    ("project-missing-input", "project {tmp}/missing.ply --out {out}", r"input cloud not found: .*missing\.ply"),
    ("project-empty-file", "project {empty_ply} --out {out}", r"empty\.ply is an empty file"),
    ("project-ply-vertex-abc", "project {ply_vertex_abc} --out {out}", r"'element vertex abc' must read 'element <name> <count>'"),
    ("project-ply-property", "project {ply_property} --out {out}", r"'property float' must read 'property <type> <name>'"),
    ("project-ply-truncated", "project {ply_truncated} --out {out}", r"truncated\.ply is truncated: its header needs 12000 bytes"),
    ("project-ply-not-ply", "project {ply_stl} --out {out}", r"is not a PLY file"),
    ("project-unknown-suffix", "project {obj} --out {out}", r"unknown point-cloud file type \.obj .*; use one of"),
    ("project-npy-truncated", "project {npy_truncated} --out {out}", r"truncated or not a NumPy file"),
    ("project-npz-truncated", "project {npz_truncated} --out {out}", r"cut\.npz is damaged or truncated .*; save the points again"),
    ("project-npz-no-points", "project {npz_two_arrays} --out {out}", r"must hold an array named 'points'"),
    ("project-npz-pickle", "project {npz_pickle} --out {out}", r"pickle"),
    ("project-depth-without-intrinsics", "project {depth_npy} --out {out}", r"reads as a depth image; give --intrinsics"),
    ("project-all-nan", "project {nan_npy} --out {out}", r"no valid points: all 5 are NaN"),
    ("project-no-points", "project {zero_npy} --out {out}", r"has no points"),
    ("project-4d-array", "project {npy_4d} --out {out}", r"must hold an \(N, 3\) or \(H, W, 3\) array"),
    ("project-text-dtype", "project {npy_text} --out {out}", r"must hold a numeric array"),
    ("project-csv-two-columns", "project {csv_two} --out {out}", r"at least 3 columns"),
    ("project-csv-words", "project {csv_words} --out {out}", r"could not read .* as an XYZ text table"),
    ("project-folder-without-clouds", "project {tmp}/nothing --out {out}", r"nothing is a folder; give a point-cloud file"),
    ("project-frame-size-100", "project {cloud} --out {out} --frame-size 100", r"frame size 100 is not a multiple of 32; choose e\.g\. 96 or 128"),
    ("project-frame-size-negative", "project {cloud} --out {out} --frame-size -32", r"frame size must be a positive integer, got -32"),
    ("project-frame-size-word", "project {cloud} --out {out} --frame-size big", r"argument --frame-size: invalid int value: 'big'; see `binseg project --help`"),
    ("project-input-channels-slope-only", "project {cloud} --out {out} --input-channels slope", r"argument --input-channels: invalid choice: 'slope'"),
    ("project-fill-kernel-even", "project {cloud} --out {out} --fill-kernel 4", r"fill kernel must be an odd integer >= 3, got 4"),
    ("project-pixel-size-word", "project {cloud} --out {out} --pixel-size fine", r"--pixel-size must be millimetres or 'auto', got 'fine'"),
    ("project-pixel-size-negative", "project {cloud} --out {out} --pixel-size -1", r"pixel size"),
    ("project-pixel-size-zero", "project {cloud} --out {out} --pixel-size 0", r"pixel size"),
    ("project-pixel-size-nan", "project {cloud} --out {out} --pixel-size nan", r"pixel size"),
    ("project-pixel-size-tiny", "project {cloud_large} --out {out} --pixel-size 0.001", r"--pixel-size"),
    ("project-roi-inverted", "project {cloud} --out {out} --roi 0.1 0 0 0.1", r"roi"),
    ("project-roi-missing-value", "project {cloud} --out {out} --roi 0 0.1 0", r"argument --roi: expected 4 arguments"),
    ("project-units-km", "project {cloud} --out {out} --units km", r"argument --units: invalid choice: 'km'"),
    ("project-coordinates-1e9", "project {cloud_huge} --out {out}", r"--units|--roi|--pixel-size"),
    ("project-depth-scale-negative", "project {depth_png} --intrinsics {k_sizeless} --out {out} --depth-scale -1", r"--depth-scale must be a positive number"),
    ("project-depth-scale-nan", "project {depth_png} --intrinsics {k_sizeless} --out {out} --depth-scale nan", r"--depth-scale must be a positive number"),
    ("project-intrinsics-fx-abc", "project {depth_npy} --intrinsics {k_fx_abc} --out {out}", r"intrinsics fx in .* must be a finite number of pixels, got 'abc'"),
    ("project-intrinsics-width-wide", "project {depth_npy} --intrinsics {k_width_wide} --out {out}", r"intrinsics width in .* got 'wide'"),
    ("project-intrinsics-k-3-numbers", "project {depth_npy} --intrinsics {k_three} --out {out}", r"intrinsics K in .* must be a 3x3 matrix of 9 finite numbers, got 3 numbers"),
    ("project-intrinsics-not-json", "project {depth_npy} --intrinsics {obj} --out {out}", r"intrinsics file .* must be JSON"),
    ("project-intrinsics-missing", "project {depth_npy} --intrinsics {tmp}/K.json --out {out}", r"intrinsics file not found"),
    ("project-intrinsics-size-mismatch", "project {depth_npy} --intrinsics {k_good} --out {out}", r"intrinsics image size 640x480 does not match"),
    ("project-extrinsics-scaled", "project {cloud} --extrinsics {t_scaled} --out {out}", r"must be a rigid transform"),
    ("project-extrinsics-nine-numbers", "project {cloud} --extrinsics {t_nine} --out {out}", r"must hold a 4x4 \(or 3x4\) matrix, got 9 numbers"),
    ("project-extrinsics-and-camera", "project {cloud} --extrinsics {t_good} --frame camera --out {out}", r"either --extrinsics .* or --frame camera"),
    ("project-out-is-a-file", "project {cloud} --out {a_file}", r"a_file"),
    # --- segment ------------------------------------------------------------------------------------------
    ("segment-missing-model", "segment {cloud} --model {tmp}/none.pt --out {out}", r"none\.pt"),
    ("segment-garbage-model", "segment {cloud} --model {garbage_pt} --out {out}", r"garbage\.pt"),
    ("segment-garbage-onnx", "segment {cloud} --model {garbage_onnx} --backend onnx --out {out}", r"garbage\.onnx"),
    ("segment-missing-input", "segment {tmp}/missing.ply --out {out}", r"input cloud not found"),
    ("segment-glob-nothing", "segment '{tmp}/*.nothing' --out {out}", r"matches no file"),
    ("segment-ply-vertex-abc", "segment {ply_vertex_abc} --out {out}", r"'element vertex abc' must read"),
    ("segment-num-threads-zero", "segment {cloud} --num-threads 0 --out {out}", r"threads"),
    ("segment-num-threads-negative", "segment {cloud} --num-threads -3 --out {out}", r"threads"),
    ("segment-backend-tensorrt", "segment {cloud} --backend tensorrt --out {out}", r"argument --backend: invalid choice"),
    # --- demo ---------------------------------------------------------------------------------------------
    ("demo-seed-negative", "demo --seed -1 --out {out}", r"seed must be .*, got -1"),
    ("demo-seed-too-large", "demo --seed 4294967296 --out {out}", r"seed must be .*, got 4294967296"),
    ("demo-seed-word", "demo --seed lucky --out {out}", r"argument --seed: invalid int value"),
    ("demo-missing-model", "demo --seed 1 --model {tmp}/none.pt --out {out}", r"none\.pt"),
    # --- train --------------------------------------------------------------------------------------------
    ("train-missing-data", "train {tmp}/nodata --out {out}", r"dataset not found: .*nodata"),
    ("train-not-a-dataset", "train {tmp}/nothing --out {out}", r"is not a binseg dataset: it has no dataset\.json"),
    ("train-truncated-scan", "train {dataset_cut} --out {out} --cache-dir {tmp}/cache --frame-size 64 --no-progress", r"cloud\.npz is damaged or truncated .*; delete the scan folder"),
    ("train-empty-dataset", "train {dataset_empty} --out {out}", r"holds no complete scan"),
    ("train-hyper-levels-9", "train {dataset} --out {out} --hyper levels=9", r"levels"),
    ("train-hyper-base-channels-negative", "train {dataset} --out {out} --hyper base_channels=-4", r"base_channels"),
    ("train-base-channels-negative", "train {dataset} --out {out} --base-channels -4", r"base_channels"),
    ("train-hyper-unknown", "train {dataset} --out {out} --hyper depth=3", r"depth"),
    ("train-hyper-in-channels", "train {dataset} --out {out} --hyper in_channels=2", r"in_channels is not a hyperparameter.*--input-channels height,slope"),
    ("train-input-channels-unknown", "train {dataset} --out {out} --input-channels height,normals", r"argument --input-channels: invalid choice: 'height,normals'"),
    ("train-input-channels-pcnn", "train {dataset} --out {out} --arch pcnn --input-channels height,slope", r"arch 'pcnn' .* takes the height channel only, got 2 input channels"),
    ("train-hyper-no-equals", "train {dataset} --out {out} --hyper levels", r"NAME=VALUE|levels"),
    ("train-epochs-zero", "train {dataset} --out {out} --epochs 0", r"epochs"),
    # --- experiment table1: refused before anything is trained or written ---------------------------------------
    ("experiment-missing-data", "experiment table1 --sim {tmp}/nodata --real {dataset} --test {dataset} --out {out}",
     r"dataset not found: .*nodata"),
    ("experiment-no-test", "experiment table1 --sim {dataset} --real {dataset} --out {out}", r"needs held-out scans"),
    ("experiment-epochs-zero", "experiment table1 --sim {dataset} --real {dataset} --test {dataset} --out {out} "
     "--epochs 0", r"--epochs must be at least 1, got 0"),
    ("experiment-fcn-hyper-zero", "experiment table1 --sim {dataset} --real {dataset} --test {dataset} --out {out} "
     "--fcn-hyper fc_channels=0", r"fc_channels of arch 'fcn8s' must be in 1\.\.4096, got 0"),
    ("train-batch-size-zero", "train {dataset} --out {out} --batch-size 0", r"batch"),
    ("train-learning-rate-negative", "train {dataset} --out {out} --learning-rate -1", r"learning"),
    ("train-val-fraction", "train {dataset} --out {out} --val-fraction 1.5", r"validation fraction|val"),
    ("train-arch-unknown", "train {dataset} --out {out} --arch unet3", r"argument --arch: invalid choice: 'unet3'"),
    ("train-crop-larger-than-frame", "train {dataset} --out {out} --frame-size 64 --crop-size 96", r"crop size 96 must not exceed the frame size 64"),
    ("train-split-file-missing", "train {dataset} --out {out} --split-file {tmp}/none.txt --cache-dir {tmp}/cache --frame-size 64 --no-progress", r"split file not found"),
    ("train-out-is-a-file", "train {dataset} --out {a_file} --cache-dir {tmp}/cache --frame-size 64 --no-progress", r"must be a folder, got a file"),
    # --- export -------------------------------------------------------------------------------------------
    ("export-missing-model", "export {tmp}/none.pt --onnx {out}/m.onnx", r"none\.pt"),
    ("export-no-onnx", "export {garbage_pt}", r"export needs an output: --onnx"),
    ("export-garbage-model", "export {garbage_pt} --onnx {out}/m.onnx", r"garbage\.pt"),
    ("export-frame-size-100", "export {model} --onnx {out}/m.onnx --frame-size 100", r"frame size 100 is not a multiple of 32"),
    # --- evaluate -----------------------------------------------------------------------------------------
    ("evaluate-missing-model", "evaluate --model {tmp}/none.pt --data {dataset} --out {out}/report", r"none\.pt"),
    ("evaluate-missing-data", "evaluate --model {model} --data {tmp}/nodata --out {out}/report", r"dataset not found"),
    ("evaluate-truncated-scan", "evaluate --model {model} --data {dataset_cut} --out {out}/report --no-progress", r"cloud\.npz is damaged or truncated"),
    ("evaluate-not-a-dataset", "evaluate --model {model} --data {tmp}/nothing --out {out}/report", r"no dataset\.json"),
    ("evaluate-worst-negative", "evaluate --model {model} --data {dataset} --out {out}/report --worst -1", r"worst"),
    ("evaluate-num-threads-zero", "evaluate --model {model} --data {dataset} --out {out}/report --num-threads 0", r"threads"),
    ("evaluate-decision-margin-nan", "evaluate --model {model} --data {dataset} --out {out}/report --decision-margin nan", r"decision margin must be a number of logits"),
    # --- calibrate ----------------------------------------------------------------------------------------
    ("calibrate-missing-model", "calibrate --model {tmp}/none.pt --data {dataset} --out {out}/m.pt", r"none\.pt"),
    ("calibrate-onnx-model", "calibrate --model {tmp}/m.onnx --data {dataset} --out {out}/m.pt", r"is an ONNX file; calibrate the \.pt checkpoint"),
    ("calibrate-not-its-training-data", "calibrate --model {model} --data {dataset} --out {out}/m.pt", r"does not hold the validation scans"),
    ("calibrate-truncated-scan", "calibrate --model {model} --data {dataset_cut} --all-scans --out {out}/m.pt --no-progress", r"cloud\.npz is damaged or truncated"),
    ("segment-decision-margin-huge", "segment {cloud} --out {out} --decision-margin 1e6", r"decision margin must be a number of logits in -20\.\.20"),
    # --- autolabel ----------------------------------------------------------------------------------------
    ("autolabel-missing-empty", "autolabel --empty {tmp}/none.npy --filled {cloud} --out {out}", r"empty scan not found"),
    ("autolabel-filled-vertex-abc", "autolabel --empty {cloud} --filled {ply_vertex_abc} --out {out}", r"'element vertex abc' must read"),
    ("autolabel-filled-truncated-dataset", "autolabel --empty {cloud} --filled {dataset_cut} --out {out}", r"cloud\.npz is damaged or truncated"),
    ("autolabel-cell-size-negative", "autolabel --empty {cloud} --filled {cloud} --out {out} --cell-size -3", r"cell size"),
    ("autolabel-d-max-zero", "autolabel --empty {cloud} --filled {cloud} --out {out} --d-max 0", r"d.max"),
    ("autolabel-closing-kernel-even", "autolabel --empty {cloud} --filled {cloud} --out {out} --closing-kernel 4", r"closing kernel must be"),
    ("autolabel-out-holds-files", "autolabel --empty {cloud} --filled {cloud} --out {used_folder}", r"already exists; choose another --out"),
    ("autolabel-bin-id-path", "autolabel --empty {cloud} --filled {cloud} --out {out} --bin-id ../x", r"bin.id"),
    # --- label-editor -------------------------------------------------------------------------------------
    ("label-editor-missing", "label-editor {tmp}/nodata --no-browser", r"nodata"),
    ("label-editor-not-a-dataset", "label-editor {tmp}/nothing --no-browser", r"no dataset\.json"),
    ("label-editor-port-negative", "label-editor {dataset} --port -1 --no-browser", r"port"),
    ("label-editor-port-too-large", "label-editor {dataset} --port 70000 --no-browser", r"port"),
    # --- simulate and preview -----------------------------------------------------------------------------
    ("simulate-scans-per-scene-negative", "simulate --out {out} --scans 2 --scans-per-scene -2", r"scans.per.scene"),
    ("simulate-scans-zero", "simulate --out {out} --scans 0", r"scans"),
    ("simulate-unknown-bin", "simulate --out {out} --scans 1 --bin crate", r"crate"),
    ("simulate-unknown-workpiece", "simulate --out {out} --scans 1 --workpiece sprocket", r"sprocket"),
    ("simulate-shard-out-of-range", "simulate --out {out} --scans 2 --shard 3/2", r"shard"),
    ("simulate-resolution-zero", "simulate --out {out} --scans 1 --resolution 0", r"resolution"),
    ("simulate-parts-negative", "simulate --out {out} --scans 1 --parts -1", r"parts"),
    ("simulate-workers-zero", "simulate --out {out} --scans 1 --workers 0", r"workers"),
    ("simulate-no-out", "simulate --scans 1", r"--out"),
    # --- cell: the bin interior from empty-bin scans ---------------------------------------------------------
    ("experiment-no-sim", "experiment table1 --out {out}", r"no --sim folder"),
    ("experiment-no-real", "experiment table1 --sim {tmp} --test {tmp} --out {out}", r"no --real or --folds"),
    ("experiment-negative-minutes", "experiment table1 --sim {tmp} --test {tmp} --data s --out {out} --minutes -2",
     r"--minutes must be a positive"),
    ("cell-missing-empty-scan", "cell --empty {tmp}/missing.ply --out {out}/cell.json", r"missing\.ply"),
    ("cell-no-empty-scan", "cell --out {out}/cell.json", r"--empty"),
    ("cell-all-nan", "cell --empty {nan_npy} --out {out}/cell.json", r"NaN"),
    ("cell-unknown-suffix", "cell --empty {obj} --out {out}/cell.json", r"unknown point-cloud file type"),
    ("level-missing-scan", "level {tmp}/missing.ply --out {out}/T.json", r"missing\.ply"),
    ("level-no-out", "level {nan_npy}", r"--out"),
    ("level-all-nan", "level {nan_npy} --out {out}/T.json", r"NaN"),
    ("level-unknown-suffix", "level {obj} --out {out}/T.json", r"unknown point-cloud file type"),
    ("segment-cell-missing", "segment {cloud} --cell {tmp}/none.json --out {out}", r"none\.json"),
    ("segment-cell-not-json", "segment {cloud} --cell {obj} --out {out}", r"cell"),
    # --- pose: CAD files and scans ---------------------------------------------------------------------------
    ("pose-missing-cad", "pose {cloud} --workpiece {tmp}/part.stl --out {out}", r"part\.stl"),
    ("pose-cad-not-a-mesh", "pose {cloud} --workpiece {csv_words} --out {out}", r"CAD|mesh|workpiece"),
    ("pose-missing-scan", "pose {tmp}/missing.ply --workpiece {tmp}/part.stl --out {out}", r"missing\.ply|part\.stl"),
    ("preview-missing", "preview {tmp}/nodata --out {out}/p.png", r"nodata"),
    ("preview-not-a-dataset", "preview {tmp}/nothing --out {out}/p.png", r"no dataset\.json"),
    ("preview-truncated-scan", "preview {dataset_cut} --out {out}/p.png", r"cloud\.npz is damaged or truncated"),
    ("preview-max-scans-zero", "preview {dataset} --out {out}/p.png --max-scans 0", r"max.scans"),
]

#: Cases whose fix belongs to another branch or area: {reason: ids}.
XFAIL: dict[str, set[str]] = {}


def _write_dataset(folder, scans):
    from binseg.io.layout import Scan, write_dataset_info, write_scan

    write_dataset_info(folder, {"name": folder.name, "source": "sim"})
    for index, points in enumerate(scans):
        labels = (points[..., 2] > 0.01).astype(np.uint8)
        write_scan(folder, index, Scan(points=points, labels=labels, meta={"label_source": "sim"}))
    return folder


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Every file a case names, written once (tiny)."""
    tmp = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(7)
    organized = [np.concatenate([np.stack(np.meshgrid(np.linspace(0, 0.06, 12), np.linspace(0, 0.05, 10)), -1),
                                 rng.uniform(0, 0.02, (10, 12, 1))], -1).astype(np.float32) for _ in range(3)]
    paths = {"tmp": tmp}

    def put(name, content):
        path = tmp / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        paths[name.replace(".", "_")] = path
        return path

    np.save(tmp / "cloud.npy", organized[0].reshape(-1, 3)), paths.update(cloud=tmp / "cloud.npy")
    np.save(tmp / "large.npy", np.concatenate([organized[0].reshape(-1, 3) * 100])), paths.update(cloud_large=tmp / "large.npy")
    np.save(tmp / "huge.npy", organized[0].reshape(-1, 3) * 1e9), paths.update(cloud_huge=tmp / "huge.npy")
    paths["empty_ply"] = put("empty.ply", b"")
    header = "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    paths["ply_vertex_abc"] = put("abc.ply", header.format("abc") + "0 0 0\n")
    paths["ply_property"] = put("prop.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n0\n")
    paths["ply_truncated"] = put("truncated.ply", header.replace("ascii", "binary_little_endian").format(1000).encode()
                                 + b"\0" * 100)
    paths["ply_stl"] = put("stl.ply", "solid cube\nfacet normal 0 0 1\n")
    paths["obj"] = put("cloud.obj", "v 0 0 0\n")
    full = (tmp / "cloud.npy").read_bytes()
    paths["npy_truncated"] = put("cut.npy", full[:-10])
    np.savez(tmp / "whole.npz", points=organized[0])
    paths["npz_truncated"] = put("cut.npz", (tmp / "whole.npz").read_bytes()[:200])
    np.savez(tmp / "two.npz", a=np.zeros(3), b=np.zeros(3)), paths.update(npz_two_arrays=tmp / "two.npz")
    np.savez(tmp / "pickle.npz", points=np.array([{"x": 1}], dtype=object)), paths.update(npz_pickle=tmp / "pickle.npz")
    np.save(tmp / "depth.npy", np.ones((4, 5), np.float32)), paths.update(depth_npy=tmp / "depth.npy")
    np.save(tmp / "nan.npy", np.full((5, 3), np.nan, np.float32)), paths.update(nan_npy=tmp / "nan.npy")
    np.save(tmp / "zero.npy", np.zeros((0, 3), np.float32)), paths.update(zero_npy=tmp / "zero.npy")
    np.save(tmp / "four.npy", np.zeros((2, 2, 2, 2), np.float32)), paths.update(npy_4d=tmp / "four.npy")
    np.save(tmp / "text.npy", np.array([["a", "b", "c"]])), paths.update(npy_text=tmp / "text.npy")
    paths["csv_two"] = put("two.csv", "x,y\n1,2\n")
    paths["csv_words"] = put("words.csv", "1,2,3\nfour,five,six\n")
    import cv2

    cv2.imwrite(str(tmp / "depth.png"), np.full((4, 5), 500, np.uint16)), paths.update(depth_png=tmp / "depth.png")
    intrinsics = {"fx": 500, "fy": 500, "cx": 2, "cy": 1.5}
    paths["k_good"] = put("k_good.json", json.dumps({**intrinsics, "width": 640, "height": 480}))
    paths["k_sizeless"] = put("k_sizeless.json", json.dumps(intrinsics))
    paths["k_fx_abc"] = put("k_fx.json", json.dumps({**intrinsics, "fx": "abc"}))
    paths["k_width_wide"] = put("k_width.json", json.dumps({**intrinsics, "width": "wide"}))
    paths["k_three"] = put("k_three.json", json.dumps({"K": [500, 2, 1.5]}))
    paths["t_good"] = put("t_good.txt", " ".join(map(str, np.eye(4).ravel())))
    paths["t_scaled"] = put("t_scaled.txt", " ".join(map(str, np.diag([2.0, 2, 2, 1]).ravel())))
    paths["t_nine"] = put("t_nine.txt", " ".join(map(str, np.eye(3).ravel())))
    paths["garbage_pt"] = put("garbage.pt", b"\x80\x04not a torch file" * 10)
    paths["garbage_onnx"] = put("garbage.onnx", b"\x08\x07not onnx" * 10)
    paths["a_file"] = put("a_file", "x")
    (tmp / "nothing").mkdir()
    used = tmp / "used"
    used.mkdir()
    (used / "precious.txt").write_text("keep")
    paths["used_folder"] = used
    paths["dataset"] = _write_dataset(tmp / "dataset", organized)
    cut = _write_dataset(tmp / "cut", organized)
    cloud = cut / "scans" / "000001" / "cloud.npz"
    cloud.write_bytes(cloud.read_bytes()[:100])
    paths["dataset_cut"] = cut
    paths["dataset_empty"] = _write_dataset(tmp / "empty_dataset", [])
    import binseg

    from pathlib import Path

    paths["model"] = Path(binseg.__file__).parent / "models" / "default.pt"
    return paths


def _params():
    for case_id, command, fragment in CASES:
        marks = [pytest.mark.xfail(reason=reason, strict=True) for reason, ids in XFAIL.items() if case_id in ids]
        yield pytest.param(command, fragment, id=case_id, marks=marks)


@pytest.mark.parametrize("command, fragment", list(_params()))
def test_bad_input_is_one_clear_line_and_exit_2(files, tmp_path, capsys, command, fragment):
    out = tmp_path / "out"
    argv = [part.format(out=out, **files) for part in shlex.split(command)]
    before = {path: path.stat().st_mtime_ns for path in files["tmp"].rglob("*") if path.is_file()}
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's refusals
        code = exit_.code
    captured = capsys.readouterr()
    error = captured.err
    assert code == 2, f"exit {code}; stderr: {error[-2000:]}"
    assert "Traceback" not in error + captured.out
    lines = [line for line in error.splitlines() if line.strip()]
    assert len(lines) == 1, error
    assert re.match(rf"binseg( {argv[0]})?: error: ", lines[0]), lines[0]
    assert re.search(fragment, lines[0]), lines[0]
    # It says what is expected or what to do, in binseg's form ("must ... got ...", "; choose ...", ...).
    assert re.search(r"must|;|not found|needs|choose|give|pass|use ", lines[0]), lines[0]
    assert not out.exists() or not any(out.rglob("*")), sorted(out.rglob("*"))
    assert not [path for path in tmp_path.rglob("*") if path.is_file()], sorted(tmp_path.rglob("*"))
    after = {path: path.stat().st_mtime_ns for path in files["tmp"].rglob("*") if path.is_file()}
    new = sorted(set(after) - set(before) - {p for p in after if "cache" in p.parts})
    assert not new and all(after[path] == stamp for path, stamp in before.items()), new


def test_the_table_covers_every_subcommand():
    from binseg.cli import build_parser

    subparsers = next(action for action in build_parser()._actions if action.dest == "command")
    covered = {shlex.split(command)[0] for _, command, _ in CASES}
    assert set(subparsers.choices) <= covered, set(subparsers.choices) - covered
    assert len(CASES) >= 60 and len({case_id for case_id, _, _ in CASES}) == len(CASES)


def test_every_subcommand_prints_its_help(capsys):
    """`binseg SUB --help` exits 0 for every subcommand (a stray % in a help text makes argparse raise instead)."""
    from binseg.cli import build_parser

    subparsers = next(action for action in build_parser()._actions if action.dest == "command")
    for name in subparsers.choices:
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        assert exit_.value.code == 0, name
        assert f"binseg {name}" in capsys.readouterr().out
