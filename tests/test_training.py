"""Training: data preparation and cache, augmentation invariants, losses, a short run that learns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from binseg._checks import InputError  # noqa: E402
from binseg.config import PreprocessConfig  # noqa: E402
from binseg.io.layout import Scan, write_dataset_info, write_scan  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402
from binseg.training import dataset as frames  # noqa: E402
from binseg.training.losses import class_mean_cross_entropy, get_loss, pixel_cross_entropy  # noqa: E402
from binseg.types import IGNORE  # noqa: E402

torch.set_num_threads(2)
#: 60 x 60 mm bins at 1 mm: every scan fits a 64-pixel frame.
PREPROCESS = PreprocessConfig(frame_size=64, pixel_size_rule="fixed")


def write_toy_dataset(folder, count, *, seed=0, labels=True):
    write_dataset_info(folder, {"name": folder.name, "source": "sim"})
    for index in range(count):
        cloud = make_toy_scene(seed=seed + index, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003,
                               num_parts=3, part_size=(0.016, 0.01), dropout=0.1)
        write_scan(folder, index, Scan(points=cloud.points, labels=cloud.labels if labels else None,
                                       meta={"label_source": "sim"}))
    return folder


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    return write_toy_dataset(root / "train", 30), write_toy_dataset(root / "test", 6, seed=1000)


def test_cache_is_keyed_by_scan_and_config(toy_data, tmp_path):
    sources = frames.list_scan_sources([toy_data[1]])
    assert [s.key for s in sources][:2] == ["test/000000", "test/000001"]
    first = frames.prepare_frames(sources[:2], PREPROCESS, tmp_path, progress=False)
    again = frames.prepare_frames(sources[:2], PREPROCESS, tmp_path, progress=False)
    assert first == again and len(set(first)) == 2
    other = frames.prepare_frames(sources[:1], PreprocessConfig(frame_size=64, fill_kernel=7,
                                                                pixel_size_rule="fixed"), tmp_path, progress=False)
    assert other[0] not in first
    from binseg.pipeline import preprocess
    from binseg.io.layout import read_scan
    from binseg.types import PointCloud

    scan = read_scan(toy_data[1] / "scans" / "000000")
    expected = preprocess(PointCloud(scan.flat_points, labels=scan.flat_labels), PREPROCESS)
    with np.load(first[0]) as archive:
        assert np.array_equal(archive["frame"], expected.network_input)
        assert np.array_equal(archive["labels"], expected.frame_labels)


def test_split_is_seeded_and_honours_a_split_file(toy_data, tmp_path):
    sources = frames.list_scan_sources([toy_data[0]])
    train, val = frames.split_sources(sources, val_fraction=0.1, seed=3)
    assert len(val) == 3 and len(train) == 27
    assert [s.key for s in frames.split_sources(sources, val_fraction=0.1, seed=3)[1]] == [s.key for s in val]
    (tmp_path / "val.txt").write_text("train/000004\n000007\n")
    train, val = frames.split_sources(sources, split_file=tmp_path / "val.txt")
    assert [s.key for s in val] == ["train/000004", "train/000007"]
    with pytest.raises(InputError, match="must name some but not all"):
        (tmp_path / "none.txt").write_text("nothing\n")
        frames.split_sources(sources, split_file=tmp_path / "none.txt")
    with pytest.raises(InputError, match="at least 2 scans"):
        frames.split_sources(sources[:1])
    with pytest.raises(InputError, match="validation fraction must be between 0 and 1"):
        frames.split_sources(sources, val_fraction=1.5)


def test_augmentation_keeps_padding_and_label_values():
    rng = np.random.default_rng(0)
    frame = np.zeros((32, 32), np.float32)
    labels = np.full((32, 32), IGNORE, np.uint8)
    is_grid = np.zeros((32, 32), bool)
    is_grid[8:24, 4:28] = True
    frame[is_grid] = rng.normal(size=is_grid.sum())
    labels[is_grid] = rng.integers(0, 2, is_grid.sum())
    for seed in range(5):
        out, out_labels = frames.augment_frame(frame, labels, is_grid, np.random.default_rng(seed),
                                               frames.Augmentation(noise_std=0.1, dropout=0.1))
        assert out.shape == (32, 32) and out.dtype == np.float32
        assert set(np.unique(out_labels)) <= {0, 1, IGNORE}
        assert np.all(out[out_labels == IGNORE] == 0)  # padding stays the standardized zero
    identity, same = frames.augment_frame(frame, labels, is_grid, rng, frames.NO_AUGMENTATION)
    assert np.array_equal(identity, frame) and np.array_equal(same, labels)
    crop, crop_labels = frames.random_crop(frame, labels, 16, np.random.default_rng(1))
    assert crop.shape == (16, 16) and (crop_labels != IGNORE).any()


def test_gain_and_tilt_by_hand():
    frame = np.zeros((4, 4), np.float32)
    frame[1:3, 1:3] = [[1, 2], [3, 4]]
    is_grid = frame != 0
    labels = np.where(is_grid, 1, IGNORE).astype(np.uint8)
    only_gain = frames.Augmentation(rotate=False, scale=0.0, flip=False, noise_std=0.0, dropout=0.0, gain=1.0)
    out, out_labels = frames.augment_frame(frame, labels, is_grid, np.random.default_rng(3), only_gain)
    factor = out[1, 1] / frame[1, 1]
    assert 0.5 <= factor <= 2.0 and np.allclose(out, frame * factor) and np.array_equal(out_labels, labels)
    only_tilt = frames.Augmentation(rotate=False, scale=0.0, flip=False, noise_std=0.0, dropout=0.0, tilt=0.5)
    out, _ = frames.augment_frame(frame, labels, is_grid, np.random.default_rng(4), only_tilt)
    added = out - frame
    assert (added[~is_grid] == 0).all()
    # A plane: equal steps along rows and along columns (ramp step 2 / 4 = 0.5 per pixel, slopes <= 0.5).
    assert added[2, 1] - added[1, 1] == pytest.approx(added[2, 2] - added[1, 2], abs=1e-6)
    assert added[1, 2] - added[1, 1] == pytest.approx(added[2, 2] - added[2, 1], abs=1e-6)
    assert abs(added[1, 2] - added[1, 1]) <= 0.25 + 1e-6


def test_frames_that_follow_the_bin_detection_are_keyed_by_its_version(toy_data, monkeypatch):
    """A bin-view frame, or one with the floor input, is made from the scan's bin detection: when the detection
    changes (DETECTION_VERSION), the cache must make new frames, not hand back the old ones. A whole-view
    frame of standardized heights uses no detection, and keeps its key."""
    import binseg.localization.bin as bin_module

    source = frames.list_scan_sources([toy_data[1]])[0]
    floor = PreprocessConfig(frame_size=64, fill_kernel=7, pixel_size_rule="fixed", height_input="floor")
    before = {(view, name): frames.cache_key(source, config, view)
              for view in ("whole", "bin") for name, config in (("plain", PREPROCESS), ("floor", floor))}
    monkeypatch.setattr(bin_module, "DETECTION_VERSION", bin_module.DETECTION_VERSION + 1)
    after = {key: frames.cache_key(source, config, key[0])
             for key, config in ((key, PREPROCESS if key[1] == "plain" else floor) for key in before)}
    assert after[("whole", "plain")] == before[("whole", "plain")]
    assert all(after[key] != before[key] for key in before if key != ("whole", "plain"))
    assert len(set(before.values())) == 4


def test_context_variation_crops_wider_and_has_its_own_cache_identity(tmp_path):
    points = np.array([[[0.0, 0.0, 0.1], [0.12, 0.0, 0.0]], [[0.5, 0.0, 0.0], [0.0, 0.05, 0.2]]], np.float32)
    write_dataset_info(tmp_path, {"name": "ctx"})
    write_scan(tmp_path, 0, Scan(points=points, labels=np.array([[1, 0], [0, 1]], np.uint8),
                                 meta={"roi_xy": [-0.1, 0.1, -0.1, 0.1]}))
    (source,) = frames.list_scan_sources([tmp_path])
    assert np.isnan(source.read().points[0, 1]).all()  # 0.12 m lies outside the roi
    margins = {}
    for seed in range(20):
        (varied,) = frames.vary_context([source], seed=seed, margins=(0.0, 0.15, None))
        scan = varied.read()
        margins[varied.identity] = (np.isfinite(scan.points[..., 0]).sum())
    # roi only: 2 points; +15 cm: 3 (0.12 m comes in); the whole view: all 4. Three cache identities.
    assert sorted(margins.values()) == [2, 3, 4]


def test_uncropped_scans_vary_around_their_bin_and_a_too_wide_view_falls_back_to_the_bin(tmp_path):
    # An uncropped simulated scan: no roi_xy, the bin's footprint in bin_roi_xy. Points at x = 0, 0.08 m,
    # 0.4 m and 3 m: the last makes the view 3 m wide, more than a 64-pixel frame holds even at 10 mm.
    points = np.array([[[0.0, 0.0, 0.1], [0.08, 0.0, 0.0]], [[0.4, 0.0, 0.0], [3.0, 0.0, 0.0]]], np.float32)
    write_dataset_info(tmp_path, {"name": "wide"})
    write_scan(tmp_path, 0, Scan(points=points, labels=np.array([[1, 0], [0, 0]], np.uint8),
                                 meta={"bin_roi_xy": [-0.05, 0.05, -0.05, 0.05]}))
    (source,) = frames.list_scan_sources([tmp_path])
    assert np.isfinite(source.read().points[..., 0]).sum() == 4  # no roi_xy: read whole
    kept = set()
    for seed in range(20):
        (varied,) = frames.vary_context([source], seed=seed, uncropped_margins=(None, 0.05, 0.4))
        kept.add(int(np.isfinite(varied.read().points[..., 0]).sum()))
    # whole view: 4; bin + 5 cm: 2 (0.08 m comes in); bin + 40 cm: 3 (0.4 m too).
    assert kept == {2, 3, 4}
    config = PreprocessConfig(frame_size=64, pixel_size=0.002, pixel_size_rule="auto")
    path = frames.prepare_frame(source, config, tmp_path / "cache")
    with np.load(path) as archive:
        labelled = archive["labels"] != IGNORE
    # The whole view does not fit, so the frame holds the bin + WIDE_VIEW_MARGIN (0.3 m): 0.4 m and 3 m are out.
    assert frames.WIDE_VIEW_MARGIN == 0.3 and labelled.sum() >= 2
    from binseg.pipeline import preprocess
    from binseg.io.layout import crop_to_roi, read_scan
    from binseg.types import PointCloud

    expected = preprocess(PointCloud(crop_to_roi(read_scan(source.folder), margin=0.3,
                                                 roi=(-0.05, 0.05, -0.05, 0.05)).flat_points), config)
    with np.load(path) as archive:
        assert np.array_equal(archive["frame"], expected.network_input)
    # A too-wide scan without a known bin is still refused, naming what to do.
    write_dataset_info(tmp_path / "nobin", {"name": "nobin"})
    write_scan(tmp_path / "nobin", 0, Scan(points=points, labels=np.zeros((2, 2), np.uint8), meta={}))
    (plain,) = frames.list_scan_sources([tmp_path / "nobin"])
    from binseg._checks import FrameFitError

    with pytest.raises(FrameFitError, match="does not fit"):
        frames.prepare_frame(plain, config, tmp_path / "cache")


def test_losses():
    logits = torch.tensor([[2.0, 0.0], [0.0, 2.0], [0.0, 0.0], [5.0, -5.0]])
    target = torch.tensor([0, 1, 1, IGNORE])
    per_pixel = torch.nn.functional.cross_entropy(logits[:3], target[:3], reduction="none")
    # class mean: background's mean (one pixel) and workpiece's mean (two pixels), averaged
    expected = (per_pixel[0] + (per_pixel[1] + per_pixel[2]) / 2) / 2
    assert torch.isclose(class_mean_cross_entropy(logits, target), expected)
    assert torch.isclose(pixel_cross_entropy(logits, target), per_pixel.mean())
    only_ignore = torch.full((4,), IGNORE)
    assert class_mean_cross_entropy(logits, only_ignore) == 0
    assert pixel_cross_entropy(logits, only_ignore) == 0
    with pytest.raises(InputError, match="unknown loss 'dice'; choose from: class_mean, pixel"):
        get_loss("dice")


def test_bad_training_input(toy_data, tmp_path):
    from binseg.training import train

    with pytest.raises(InputError, match="unknown training option 'epoch'"):
        train(data=[toy_data[0]], out=tmp_path, epoch=3)
    with pytest.raises(InputError, match="unknown arch 'unet3'"):
        train(data=[toy_data[0]], out=tmp_path, arch="unet3", preprocess=PREPROCESS, cache_dir=tmp_path / "c",
              progress=False)
    with pytest.raises(FileNotFoundError):
        train(data=[tmp_path / "missing"], out=tmp_path)
    empty = tmp_path / "empty"
    write_dataset_info(empty, {"name": "empty"})
    with pytest.raises(InputError, match="holds no complete scan"):
        train(data=[empty], out=tmp_path)
    unlabelled = write_toy_dataset(tmp_path / "unlabelled", 2, labels=False)
    with pytest.raises(InputError, match="has no labels"):
        train(data=[unlabelled], out=tmp_path / "run", preprocess=PREPROCESS, cache_dir=tmp_path / "c",
              progress=False)
    with pytest.raises(InputError, match="pretrained backbone is a VGG16 for arch fcn8s"):
        train(data=[toy_data[0]], out=tmp_path, pretrained_backbone=tmp_path / "vgg.pth")
    with pytest.raises(InputError, match="crop size 96 must not exceed the frame size 64"):
        train(data=[toy_data[0]], out=tmp_path, preprocess=PREPROCESS, crop_size=96)
    assert not (tmp_path / "run" / "best.pt").exists()


def test_short_training_run_beats_a_constant_predictor(toy_data, tmp_path):
    from binseg.evaluation.metrics import confusion_matrix, mean_iou
    from binseg.network.checkpoint import load_checkpoint
    from binseg.network.predict import predict_mask
    from binseg.training import train

    best = train(data=[toy_data[0]], out=tmp_path / "run", preprocess=PREPROCESS, arch="unet",
                 hyper={"base_channels": 8, "levels": 3}, epochs=12, batch_size=6, learning_rate=3e-3,
                 cache_dir=tmp_path / "cache", progress=False)
    assert best == tmp_path / "run" / "best.pt"
    for name in ("best.pt", "last.pt", "curves.png", "train.json", "checkpoints/last.ckpt"):
        assert (tmp_path / "run" / name).is_file(), name
    loaded = load_checkpoint(best)
    assert loaded.preprocess == PREPROCESS and loaded.meta["training"]["train"]["num_scans"] == 27
    assert loaded.meta["best_val_loss"] < 0.69  # below the loss of a 50/50 guess, ln 2
    # best.pt is calibrated on the 3 validation scans: its margin is the table's best, and the table's figures
    # are what segment gives at each margin (pooled point confusion of the labelled points, computed here), edge
    # points refined as segment refines them.
    from binseg.evaluation.metrics import point_truth
    from binseg.segment import Segmenter

    calibration = loaded.meta["calibration"]
    val_keys = loaded.meta["training"]["val_scans"]
    assert calibration["num_scans"] == len(val_keys) == 3
    table = {row["margin"]: row["point_mean_iou"] for row in calibration["table"]}
    assert loaded.meta["decision_margin"] == max(table, key=lambda m: (table[m], -m))
    val_scans = [source.read() for source in frames.list_scan_sources([toy_data[0]]) if source.key in val_keys]
    for margin in (0.0, loaded.meta["decision_margin"]):
        segmenter = Segmenter.from_loaded(loaded, decision_margin=margin, track_bin=False)
        pooled = sum(confusion_matrix(segmenter.segment(scan.points).labels.reshape(-1),
                                      point_truth(scan.to_cloud())) for scan in val_scans)
        assert mean_iou(pooled) == pytest.approx(table[margin], abs=1e-5)
    test_frames = frames.prepare_frames(frames.list_scan_sources([toy_data[1]]), PREPROCESS,
                                        tmp_path / "cache", progress=False)
    confusion, constant = np.zeros((2, 2), np.int64), np.zeros((2, 2), np.int64)
    for path in test_frames:
        with np.load(path) as archive:
            frame, labels = archive["frame"], archive["labels"]
        confusion += confusion_matrix(predict_mask(loaded.model, frame), labels)
        constant += confusion_matrix(np.zeros_like(labels, bool), labels)  # the majority class, background
    assert mean_iou(confusion) > mean_iou(constant) + 0.2
    assert mean_iou(confusion) > 0.75

    # resuming continues from last.ckpt for the extra epochs only
    train(data=[toy_data[0]], out=tmp_path / "run", preprocess=PREPROCESS, arch="unet",
          hyper={"base_channels": 8, "levels": 3}, epochs=13, batch_size=6, learning_rate=3e-3,
          cache_dir=tmp_path / "cache", progress=False, resume=True)
    assert load_checkpoint(tmp_path / "run" / "last.pt").meta["epoch"] == 12


def test_patchwise_baseline_trains(toy_data, tmp_path):
    from binseg.network.checkpoint import load_checkpoint
    from binseg.training import train

    best = train(data=[toy_data[1]], out=tmp_path / "pcnn", preprocess=PREPROCESS, arch="pcnn",
                 hyper={"patch_size": 9, "channels": 4}, epochs=2, batch_size=3, learning_rate=1e-3,
                 patch_pixels=256, cache_dir=tmp_path / "cache", progress=False, augment=False)
    assert load_checkpoint(best, arch="pcnn").hyper["patch_size"] == 9


def test_init_from_starts_at_the_given_weights(toy_data, tmp_path):
    from binseg.network.build import create_model
    from binseg.network.checkpoint import load_checkpoint, save_checkpoint
    from binseg.training import train

    torch.manual_seed(5)
    start = create_model("unet", base_channels=4, levels=2)
    save_checkpoint(tmp_path / "start.pt", start, arch="unet", hyper={"base_channels": 4, "levels": 2},
                    preprocess=PREPROCESS)
    options = dict(data=[toy_data[0]], preprocess=PREPROCESS, cache_dir=tmp_path / "c", progress=False,
                   epochs=1, batch_size=8, learning_rate=1e-12, init_from=tmp_path / "start.pt",
                   augment=False, context=False, view="whole")  # whole: the recommendation comes from the start
    best = train(out=tmp_path / "run", hyper={"base_channels": 4, "levels": 2}, **options)
    trained = load_checkpoint(best).model.state_dict()
    for name, tensor in start.state_dict().items():
        if tensor.is_floating_point() and "running" not in name:  # BatchNorm statistics do move
            assert torch.allclose(trained[name], tensor, atol=1e-6), name
    assert "localize" not in load_checkpoint(best).meta  # the start model did not recommend localization
    save_checkpoint(tmp_path / "loc.pt", start, arch="unet", hyper={"base_channels": 4, "levels": 2},
                    preprocess=PREPROCESS, meta={"localize": True})
    tuned = train(out=tmp_path / "run_loc", hyper={"base_channels": 4, "levels": 2},
                  **dict(options, init_from=tmp_path / "loc.pt"))
    assert load_checkpoint(tuned).meta["localize"] is True  # fine-tuned from one that does: it does too
    # Other levels are refused; more base channels grow the start instead (tests/test_widen.py).
    with pytest.raises(InputError, match="has hyperparameters"):
        train(out=tmp_path / "other", hyper={"base_channels": 4, "levels": 3}, **options)


def test_training_frames_keep_the_trained_frame_and_the_checkpoint_keeps_frame_growth(toy_data, tmp_path):
    # Frames of one size batch together: a preprocessing with frame growth trains on frame_size frames (here 32,
    # the 61-cell toy bins cropped), and the checkpoint carries the growth on, so segment frames a roi whole (64).
    from dataclasses import replace

    from binseg.network.checkpoint import load_checkpoint
    from binseg.segment import Segmenter
    from binseg.training import train

    grown = replace(PREPROCESS, frame_size=32, max_pixel_size=0.001, max_frame_size=64)
    best = train(data=[toy_data[0]], out=tmp_path / "run", preprocess=grown, cache_dir=tmp_path / "c",
                 progress=False, epochs=1, batch_size=8, hyper={"base_channels": 4, "levels": 2}, augment=False,
                 context=False, view="whole")
    frames = sorted((tmp_path / "c").rglob("*.npz"))
    assert frames and all(np.load(f)["frame"].shape == (32, 32) for f in frames)
    assert load_checkpoint(best).preprocess == grown
    scan = make_toy_scene(seed=3, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003, num_parts=3,
                          part_size=(0.016, 0.01))
    result = Segmenter.load(best, roi=(-0.03, 0.03, -0.03, 0.03)).segment(scan.points)
    assert result.frame_mask.shape == (64, 64) and result.prepared.framing.cells_in_frame().all()


@pytest.mark.parametrize("hyper, message", [("levels=9", "hyperparameter levels of arch 'unet' must be in 1..6, got 9"),
                                            ("base_channels=-4", "base_channels of arch 'unet' must be in 1..256"),
                                            ("base_channels=100000", "must be in 1..256")])
def test_train_refuses_bad_hyperparameters_before_any_work(toy_data, tmp_path, capsys, hyper, message):
    from binseg.cli import main

    out = tmp_path / "run"
    code = main(["train", str(toy_data[1]), "--out", str(out), "--hyper", hyper, "--frame-size", "64",
                 "--cache-dir", str(tmp_path / "cache"), "--no-progress"])
    error = capsys.readouterr().err
    assert code == 2 and message in error and error.count("\n") == 1 and "Traceback" not in error
    assert not (tmp_path / "cache").exists() and not out.exists()


def test_training_into_a_used_folder_is_refused_without_resume(toy_data, tmp_path, capsys):
    from binseg.cli import main

    out = tmp_path / "run"
    argv = ["train", str(toy_data[1]), "--out", str(out), "--frame-size", "64", "--pixel-size-rule", "fixed",
            "--base-channels", "4", "--hyper", "levels=2", "--epochs", "1", "--batch-size", "3",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    first = (out / "best.pt").read_bytes()
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert f"--out {out} already holds files" in error and "pass --resume" in error and "a new --out" in error
    assert error.count("\n") == 1 and (out / "best.pt").read_bytes() == first
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["best.ckpt", "last.ckpt"]
    (out / "checkpoints" / "last.ckpt").unlink()
    assert main(argv + ["--resume"]) == 2
    assert "--resume needs" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(argv[:2] + ["--out", str(tmp_path / "file")] + argv[4:]) == 2
    assert "must be a folder, got a file" in capsys.readouterr().err


@pytest.mark.slow
def test_two_process_cpu_ddp_exports_once_and_every_rank_exits_0(toy_data, tmp_path):
    # A user's multi-GPU or multi-node run behaves like this: Lightning re-launches the command once per
    # extra rank (here 1), each trains on its shard, and only rank 0 may export and print.
    import os
    import subprocess
    import sys
    from pathlib import Path

    import binseg
    from binseg.network.checkpoint import load_checkpoint

    source = str(Path(binseg.__file__).parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [source, os.environ.get("PYTHONPATH")])),
           "OMP_NUM_THREADS": "1"}
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "binseg.cli", "train", str(toy_data[1]), "--out", str(out), "--frame-size", "64",
         "--pixel-size-rule", "fixed", "--base-channels", "4", "--hyper", "levels=2", "--epochs", "1",
         "--batch-size", "3", "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--accelerator", "cpu",
         "--devices", "2", "--strategy", "ddp", "--num-threads", "1"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Starting with 2 processes" in result.stderr  # Lightning's word that both ranks joined
    assert "binseg train: error" not in result.stderr and "Traceback" not in result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("best unet checkpoint") and str(out / "best.pt") in lines[0]
    assert load_checkpoint(out / "best.pt").meta["epoch"] == 0 and (out / "train.json").is_file()


def test_each_training_option_is_declared_once_and_reaches_train_config():
    import argparse
    from dataclasses import fields

    from binseg.cli import build_parser
    from binseg.training.options import TrainConfig, make_train_config, train_options_from_args

    parser = build_parser()
    (subparsers,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    train_parser = subparsers.choices["train"]
    dests = {action.dest for action in train_parser._actions}
    assert {f.name for f in fields(TrainConfig)} <= dests  # one flag per field, derived from the dataclass
    base = ["train", "data", "--out", "run"]
    assert train_options_from_args(parser.parse_args(base)) == {}  # defaults stay in TrainConfig
    args = parser.parse_args(base + ["--no-augment", "--lr", "0.5", "--devices", "2", "--hyper", "levels=2",
                                     "--hyper", "separable=true", "--resume", "--cache-dir", "c", "--arch", "pcnn"])
    assert train_options_from_args(args) == {"augment": False, "learning_rate": 0.5, "devices": 2, "resume": True,
                                             "hyper": {"levels": 2, "separable": True}, "cache_dir": Path("c"),
                                             "arch": "pcnn"}
    config = make_train_config(**{**train_options_from_args(args), "arch": "unet"})
    assert config.augment is False and config.context is True and config.epochs == 350
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--loss", "dice"])


@pytest.mark.parametrize("error, is_out_of_memory", [
    (torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB"), True),
    (MemoryError(), True),
    # A failure that merely mentions memory is not an out-of-memory: it must surface unchanged.
    (RuntimeError("DataLoader worker (pid 12) is killed by signal: Bus error. It is possible that dataloader's "
                  "workers are out of shared memory"), False),
    (RuntimeError("expected scalar type Float but found Half"), False),
    (OSError(28, "No space left on device"), "disk"),  # errno.ENOSPC from Lightning's log or .ckpt writes
    (OSError(5, "Input/output error"), False),
])
def test_out_of_memory_is_recognised_by_type_not_by_text(toy_data, tmp_path, monkeypatch, error, is_out_of_memory):
    import lightning

    from binseg.training import train

    def fit(*args, **kwargs):
        raise error

    monkeypatch.setattr(lightning.Trainer, "fit", fit)
    options = dict(data=[toy_data[1]], out=tmp_path / "run", preprocess=PREPROCESS, hyper={"base_channels": 4,
                   "levels": 2}, epochs=1, batch_size=3, cache_dir=tmp_path / "cache", progress=False)
    if is_out_of_memory == "disk":
        with pytest.raises(InputError, match="no space left on the disk of .*run while training wrote"):
            train(**options)
    elif is_out_of_memory:
        with pytest.raises(InputError, match="ran out of memory on 64-pixel frames with batch size 3; lower"):
            train(**options)
    else:
        with pytest.raises(type(error)) as raised:
            train(**options)
        assert raised.value is error


def test_a_damaged_frame_cache_entry_is_rebuilt_not_trusted(toy_data, tmp_path, caplog):
    sources = frames.list_scan_sources([toy_data[1]])[:3]
    paths = frames.prepare_frames(sources, PREPROCESS, tmp_path, progress=False)
    whole = [path.read_bytes() for path in paths]
    paths[0].write_bytes(whole[0][: len(whole[0]) // 2])  # torn write (disk full, kill -9 of another tool)
    flipped = bytearray(whole[1])
    flipped[len(flipped) // 2] ^= 0xFF  # a bit flip inside the stored frame: only the zip CRC sees it
    paths[1].write_bytes(bytes(flipped))
    from binseg.io.atomic import atomic_write_npz

    atomic_write_npz(paths[2], compress=False, frame=np.zeros((32, 32), np.float32),  # a foreign frame size
                     labels=np.zeros((32, 32), np.uint8), is_grid=np.ones((32, 32), bool))
    with caplog.at_level("WARNING", logger="binseg.training.dataset"):
        again = frames.prepare_frames(sources, PREPROCESS, tmp_path, progress=False)
    assert again == paths and [path.read_bytes() for path in again] == whole
    assert sum("is damaged; rebuilding it" in record.message for record in caplog.records) == 3
    caplog.clear()
    frames.prepare_frames(sources, PREPROCESS, tmp_path, progress=False)  # whole entries are reused silently
    assert not caplog.records
    dataset = frames.FrameDataset(again)
    assert dataset[0][0].shape == (1, 64, 64)


def test_a_cell_makes_training_labels_background_outside_its_interior(toy_data, tmp_path):
    """train --cell: frames on the cell's roi, every point outside its interior background (here an
    interior that keeps the half x < 0 of the toy bins, centred at the origin); the checkpoint keeps
    the preprocessing without the roi."""
    from binseg.cli import main
    from binseg.localization import Cell, write_cell
    from binseg.network.checkpoint import load_checkpoint
    from binseg.training.loop import _restrict_to_cell
    from binseg.types import BACKGROUND, WORKPIECE

    polygon = np.array([[-0.04, -0.04], [0.0, -0.04], [0.0, 0.04], [-0.04, 0.04]])
    cell = Cell(kind="bin", floor_plane=np.array([0.0, 0.0, 1.0, 0.0]), support_plane=None,
                inner_polygon_xy=polygon, floor_polygon_xy=polygon, rim_z=0.02, floor_z=0.0,
                roi=(-0.04, 0.04, -0.04, 0.04))
    cell_file = write_cell(tmp_path / "cell.json", cell)
    sources = frames.list_scan_sources([toy_data[1]])
    train_sources, val_sources, frame_preprocess = _restrict_to_cell(sources[:2], sources[2:3], PREPROCESS, cell_file)
    assert frame_preprocess.roi == cell.roi and len(val_sources) == 1
    plain, limited = sources[0].read(), train_sources[0].read()
    x = plain.flat_points[:, 0]
    right, left = x >= 0.001, x < -0.001  # the outline is rasterized at 1 mm
    assert (plain.flat_labels[right] == WORKPIECE).any()
    assert np.all(limited.flat_labels[right] == BACKGROUND)
    assert np.array_equal(limited.flat_labels[left], plain.flat_labels[left])
    assert train_sources[0].identity != sources[0].identity  # its own frame cache entry

    out = tmp_path / "run"
    assert main(["train", str(toy_data[1]), "--out", str(out), "--cell", str(cell_file), "--epochs", "1",
                 "--frame-size", "64", "--pixel-size-rule", "fixed", "--base-channels", "4", "--hyper", "levels=2",
                 "--batch-size", "3", "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    loaded = load_checkpoint(out / "best.pt")
    assert loaded.preprocess.roi is None
    # With a cell, the run's calibration also measured the height prior, at the chosen margin, and chose the
    # best of its table (of equals: the smallest bias, then the highest thresholds).
    from binseg.evaluation.calibrate import PRIOR_BIASES, PRIOR_MIN_HEIGHTS, PRIOR_NOISE_SIGMAS

    record = loaded.meta["prior_calibration"]
    table = {(row["bias"], row["min_height"], row["noise_sigmas"]): row["point_mean_iou"] for row in record["table"]}
    assert len(table) == len(PRIOR_BIASES) * len(PRIOR_MIN_HEIGHTS) * len(PRIOR_NOISE_SIGMAS)
    assert record["margin"] == loaded.meta["decision_margin"]
    best_value = max(v for v in table.values() if v == v)
    chosen = max((key for key, v in table.items() if v == best_value), key=lambda k: (-k[0], k[1], k[2]))
    assert (loaded.meta["height_prior_bias"], loaded.meta["height_prior_min_height"],
            loaded.meta["height_prior_noise_sigmas"]) == chosen


def test_floor_input_frames_are_built_on_the_floor_segment_would_locate(tmp_path):
    from binseg.localization import locate_bin
    from binseg.localization.scenes import make_tote_scene, random_tote_scene
    from binseg.pipeline import preprocess
    from binseg.types import PointCloud

    points = make_tote_scene(random_tote_scene(3, num_parts=6))
    labels = np.zeros(len(points), np.uint8)
    write_dataset_info(tmp_path, {"name": "tote"})
    write_scan(tmp_path, 0, Scan(points=points, labels=labels, meta={}))
    (source,) = frames.list_scan_sources([tmp_path])
    config = PreprocessConfig(frame_size=256, pixel_size=0.002, pixel_size_rule="auto", fill_kernel=3,
                              height_input="floor")
    path = frames.prepare_frame(source, config, tmp_path / "cache")
    located = locate_bin(points)
    assert located is not None
    expected = preprocess(PointCloud(points, labels=labels), config, floor_plane=located.floor_plane)
    assert expected.height_reference["floor"] == "located"
    with np.load(path) as archive:
        np.testing.assert_array_equal(archive["frame"], expected.network_input)
    # A scan with no bin in view (a flat table) is framed on its support plane instead, as segment does.
    table = np.column_stack([np.random.default_rng(0).uniform(0, 0.3, (3000, 2)), np.full(3000, 0.4)])
    write_dataset_info(tmp_path / "flat", {"name": "flat"})
    write_scan(tmp_path / "flat", 0, Scan(points=table.astype(np.float32), labels=np.zeros(3000, np.uint8), meta={}))
    (flat,) = frames.list_scan_sources([tmp_path / "flat"])
    with np.load(frames.prepare_frame(flat, config, tmp_path / "cache")) as archive:
        is_grid = archive["is_grid"]
        np.testing.assert_allclose(archive["frame"][is_grid], 0.0, atol=1e-3)  # the table is its own floor


def test_bin_view_frames_a_scan_as_segment_does_and_ignores_what_segment_makes_background(tmp_path):
    """view="bin": the cached frame is the network input segment builds for the scan (the located bin's roi and
    floor), and the loss sees only the pixels segment lets the network decide: inside the located interior."""
    import cv2

    from binseg.localization import locate_bin
    from binseg.localization.scenes import make_tote_scene, random_tote_scene
    from binseg.pipeline import segment_cloud
    from binseg.types import PointCloud

    points = make_tote_scene(random_tote_scene(3, num_parts=6))
    labels = np.ones(len(points), np.uint8)  # everything workpiece: what stays labelled shows the view's choice
    write_dataset_info(tmp_path, {"name": "tote"})
    write_scan(tmp_path, 0, Scan(points=points, labels=labels, meta={}))
    (source,) = frames.list_scan_sources([tmp_path])
    config = PreprocessConfig(frame_size=256, pixel_size=0.002, pixel_size_rule="auto", fill_kernel=3,
                              height_input="floor")
    located = locate_bin(points)
    assert located is not None
    segmented = segment_cloud(PointCloud(points), lambda batch: np.zeros((1, 2, 256, 256), np.float32), config,
                              region=located)
    seen = segmented.prepared
    with np.load(frames.prepare_frame(source, config, tmp_path / "cache", view="bin")) as archive:
        np.testing.assert_array_equal(archive["frame"], seen.network_input)
        np.testing.assert_array_equal(archive["is_grid"], seen.is_grid)
        frame_labels = archive["labels"]
        assert float(archive["pixel_size"]) == seen.depth_map.grid.pixel_size
    # By hand: each frame pixel's cell centre against the located outline (cv2's signed distance, in pixels), in
    # the grid's frame (turned along the bin, Segmentation.turn).
    xs, ys = seen.depth_map.grid.cell_centres()
    pixel = seen.depth_map.grid.pixel_size
    polygon = (segmented.grid_region.inner_polygon_xy / pixel).astype(np.float32).reshape(-1, 1, 2)
    centres = np.stack(np.meshgrid(xs / pixel, ys / pixel), axis=-1)
    depth = np.array([[cv2.pointPolygonTest(polygon, (float(x), float(y)), True) for x, y in row] for row in centres])
    inside = seen.framing.to_frame(depth, fill_value=-1e9)
    labelled = frame_labels != IGNORE
    # Nothing beyond the outline is in the loss; a filled hole takes its neighbours' label, so the edge blurs
    # by a pixel or two.
    assert labelled.any() and (inside[labelled] > -3).all()
    deep_inside = (inside > 2) & seen.is_grid
    assert labelled[deep_inside].mean() > 0.95  # and the interior is (a few unmeasured cells aside)
    # The whole view keeps the labels around the bin, and has its own cache entry.
    with np.load(frames.prepare_frame(source, config, tmp_path / "cache", view="whole")) as archive:
        assert (archive["labels"] != IGNORE).sum() > labelled.sum()
    with pytest.raises(InputError, match="view must be one of bin, whole"):
        frames.prepare_frame(source, config, tmp_path / "cache", view="room")
    # No bin in view (a flat table): the whole view, as segment frames it.
    table = np.column_stack([np.random.default_rng(0).uniform(0, 0.3, (3000, 2)), np.full(3000, 0.4)])
    write_dataset_info(tmp_path / "flat", {"name": "flat"})
    write_scan(tmp_path / "flat", 0, Scan(points=table.astype(np.float32), labels=np.zeros(3000, np.uint8), meta={}))
    (flat,) = frames.list_scan_sources([tmp_path / "flat"])
    for view in ("bin", "whole"):
        with np.load(frames.prepare_frame(flat, config, tmp_path / "cache", view=view)) as archive:
            assert (archive["labels"] == 0).sum() > 1000, view


def test_last_checkpoint_is_the_last_epoch_even_when_the_best_is_earlier(toy_data, tmp_path):
    """last.pt / last.ckpt (what --resume continues from) hold the last epoch run, best.pt the epoch of the lowest
    logged validation loss. A learning rate far too high for the toy run (0.1) makes its last epoch worse than
    its best (the logged losses: 739, 10.5, 0.97, 0.66, 3.1); Lightning's save_last alone copies only the best."""
    import csv

    from binseg.network.checkpoint import load_checkpoint
    from binseg.training import train
    from binseg.training.loop import _read_lightning_checkpoint

    out = tmp_path / "run"
    train(data=[toy_data[0]], out=out, preprocess=PREPROCESS, arch="unet", hyper={"base_channels": 8, "levels": 3},
          epochs=5, batch_size=6, learning_rate=0.1, cache_dir=tmp_path / "cache", progress=False, calibrate=False)
    with open(next((out / "logs").rglob("metrics.csv"))) as handle:
        val_losses = [float(row["val_loss"]) for row in csv.DictReader(handle) if row.get("val_loss")]
    assert len(val_losses) == 5
    best_epoch = int(np.argmin(val_losses))
    assert load_checkpoint(out / "best.pt").meta["epoch"] == best_epoch
    assert load_checkpoint(out / "best.pt").meta["localize"]  # trained on the located bin's frames (view bin)
    assert load_checkpoint(out / "last.pt").meta["epoch"] == 4
    assert _read_lightning_checkpoint(out / "checkpoints" / "last.ckpt")["epoch"] == 4
