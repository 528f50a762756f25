"""`binseg train --recipe paper`: every point of the paper's training checked on the resolved configuration
(what the `train` handler passes on), on the frames it caches and on a short run; the default recipe is
unchanged."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lightning")

from binseg.config import REALTIME_PREPROCESS, PreprocessConfig  # noqa: E402
from binseg.pipeline import preprocess  # noqa: E402
from binseg.synthetic import make_toy_scene  # noqa: E402
from binseg.training import dataset as frames  # noqa: E402
from binseg.training.options import PAPER_PREPROCESS, TrainConfig, make_train_config  # noqa: E402
from binseg.types import BACKGROUND, IGNORE, PointCloud  # noqa: E402

torch.set_num_threads(2)


def _resolved(argv: list[str]):
    """(TrainConfig, PreprocessConfig) that `binseg train ARGV` trains with."""
    from binseg.cli import build_parser
    from binseg.training.command import resolve_train_args

    options, preprocess_config = resolve_train_args(build_parser().parse_args(["train", "data", "--out", "run", *argv]))
    return make_train_config(**options), preprocess_config


def _train_help() -> str:
    import argparse

    from binseg.cli import build_parser

    parser = build_parser()
    (subparsers,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return " ".join(subparsers.choices["train"].format_help().split())


def test_paper_recipe_is_the_papers_training():
    from binseg.network.build import resolve_hyper
    from binseg.training.loop import augmentation_of, padding_label_of

    config, preprocess_config = _resolved(["--recipe", "paper"])
    # FCN-8s on VGG16 at full width (fc6/fc7 of 4096 channels, dropout 0.5 as in FCN)
    assert config.arch == "fcn8s" and resolve_hyper(config.arch, **config.hyper) == {"fc_channels": 4096, "dropout": 0.5,
                                                                                "base_channels": 64}
    # 800 x 800 frames, r = 1 mm with the 2r rule, blur-5 filling, standardized over the whole padded frame
    assert preprocess_config == PreprocessConfig(frame_size=800, pixel_size=0.001, pixel_size_rule="paper",
                                                 fill_kernel=5, roi=None, standardize_over="frame")
    # class-averaged cross-entropy, padding labelled background
    assert config.loss == "class_mean" and padding_label_of(config) == BACKGROUND
    # Adam with a fixed 1e-5, batch 12, 350 epochs, no wall-time stop
    assert (config.learning_rate, config.scheduler, config.batch_size, config.epochs, config.max_minutes) == \
        (1e-5, "none", 12, 350, None)
    # a 10 % validation split, whole frames
    assert config.val_fraction == 0.1 and config.split_file is None and config.crop_size is None
    # flips, scaling and rotation only: no noise, dropout, gain, tilt or floor-context variation
    assert augmentation_of(config) == frames.Augmentation(rotate=True, scale=0.1, flip=True, noise_std=0.0,
                                                          dropout=0.0, gain=0.0, tilt=0.0)
    assert config.context is False and config.init_from is None
    # the ImageNet backbone is taken from a local file when given
    with_backbone, _ = _resolved(["--recipe", "paper", "--pretrained-backbone", "vgg16.pth"])
    assert with_backbone.pretrained_backbone == Path("vgg16.pth") and with_backbone.arch == "fcn8s"


def test_default_recipe_is_the_realtime_one_and_unchanged():
    from binseg.training.loop import augmentation_of, padding_label_of

    config, preprocess_config = _resolved([])
    assert config == TrainConfig() and config.recipe == "realtime"
    assert preprocess_config == REALTIME_PREPROCESS and preprocess_config.standardize_over == "grid"
    assert (preprocess_config.frame_size, preprocess_config.pixel_size, preprocess_config.pixel_size_rule) == \
        (256, 0.002, "auto")
    assert config.arch == "unet" and config.scheduler == "plateau" and padding_label_of(config) == IGNORE
    assert augmentation_of(config) == frames.Augmentation(noise_std=0.02, dropout=0.02, gain=0.5, tilt=0.3)


def test_flags_change_a_recipe_one_value_at_a_time():
    config, preprocess_config = _resolved(["--recipe", "paper", "--frame-size", "64", "--epochs", "2",
                                           "--hyper", "fc_channels=16", "--scheduler", "plateau"])
    assert preprocess_config == replace(PAPER_PREPROCESS, frame_size=64)
    assert (config.epochs, config.hyper, config.scheduler, config.learning_rate) == (2, {"fc_channels": 16},
                                                                                     "plateau", 1e-5)
    config, _ = _resolved(["--recipe", "paper", "--arch", "pcnn", "--base-channels", "4"])
    assert config.arch == "pcnn" and config.hyper == {"channels": 4}  # the shortcut follows the arch in use
    from binseg._checks import InputError

    with pytest.raises(InputError, match="unknown recipe 'fast'; choose from: realtime, paper"):
        make_train_config(recipe="fast")


def test_help_names_both_recipes_and_shows_the_defaults_that_apply():
    text = _train_help()
    assert "--recipe {realtime,paper}" in text and "realtime (the default)" in text
    for fragment in ("network frame side, multiple of 32 (default 256; --recipe paper: 800)",
                     "resolution factor r in millimetres (default 2; --recipe paper: 1)",
                     "crop the rest (default auto; --recipe paper: paper)",
                     "(default plateau; --recipe paper: none)", "(default unet; --recipe paper: fcn8s)",
                     "(default ignore; --recipe paper: background)", "(default 0.02; --recipe paper: 0.0)",
                     "Adam step size (default 1e-05)", "(default 350)", "(default 12)"):
        assert fragment in text, fragment
    assert "defaults: the paper's" not in text and "Defaults not shown here" not in text


def _rectangle_cloud(width: float, height: float, seed: int = 0) -> PointCloud:
    xy = np.random.default_rng(seed).uniform((0, 0), (width, height), size=(200_000, 2))
    return PointCloud(np.column_stack([xy, np.full(len(xy), 0.01)]).astype(np.float32))


@pytest.mark.parametrize("size_m, pixel_mm", [((0.7, 0.5), 1.0), ((0.9, 0.7), 1.0), ((1.0, 0.9), 2.0)])
def test_paper_preprocessing_uses_r_or_2r_when_both_sides_exceed_800_pixels(size_m, pixel_mm):
    # 0.9 x 0.7 m: only one side exceeds 800 mm, so r stays 1 mm and the long side is cropped
    prepared = preprocess(_rectangle_cloud(*size_m), PAPER_PREPROCESS)
    assert prepared.depth_map.grid.pixel_size == pytest.approx(pixel_mm / 1000)
    assert prepared.network_input.shape == (800, 800)


def _toy_cloud(seed=0):
    return make_toy_scene(seed=seed, bin_size=(0.04, 0.03), wall_height=0.02, wall_thickness=0.003, num_parts=2,
                          part_size=(0.012, 0.008), dropout=0.1)


def test_standardization_over_the_whole_padded_frame():
    config = PreprocessConfig(frame_size=64, pixel_size=0.001, pixel_size_rule="fixed", standardize_over="frame")
    cloud = _toy_cloud()
    prepared = preprocess(cloud, config)
    is_grid = prepared.is_grid
    assert 0 < is_grid.sum() < 64 * 64  # a 40 x 30 mm bin at 1 mm: padded
    # independently: the filled map placed in a frame of zeros, then standardized over all 64 x 64 pixels
    heights = np.zeros((64, 64))
    heights[is_grid] = prepared.filled.ravel()  # the grid is one block, in row-major order as the frame's
    expected = (heights - heights.mean()) / heights.std()
    assert np.allclose(prepared.network_input, expected, atol=1e-5)
    assert prepared.height_reference["offset_m"] == pytest.approx(heights.mean())
    assert prepared.height_reference["scale_m"] == pytest.approx(heights.std())
    assert np.allclose(prepared.network_input[~is_grid], -heights.mean() / heights.std(), atol=1e-6)
    assert prepared.padding_value == pytest.approx(-heights.mean() / heights.std())
    assert prepared.summary()["height_input"]["padding"].startswith("included as height 0")
    # the default leaves padding out of the statistics and at exactly 0, as before
    default = preprocess(cloud, replace(config, standardize_over="grid"))
    inside = prepared.filled.ravel()
    assert np.allclose(default.network_input[is_grid], (inside - inside.mean()) / inside.std(), atol=1e-5)
    assert (default.network_input[~is_grid] == 0).all() and default.padding_value == 0.0
    from binseg._checks import InputError

    with pytest.raises(InputError, match="standardize_over must be one of grid, frame, got 'bin'"):
        PreprocessConfig(standardize_over="bin")


def test_training_frames_label_padding_background_and_augmentation_brings_in_padding(tmp_path):
    from binseg.io.layout import Scan, write_dataset_info, write_scan

    folder = tmp_path / "toy"
    write_dataset_info(folder, {"name": "toy", "source": "sim"})
    cloud = _toy_cloud(seed=3)
    lifted = cloud.points + np.float32([0, 0, 0.05])  # the floor 5 cm above height 0, so padding differs from it
    write_scan(folder, 0, Scan(points=lifted, labels=cloud.labels, meta={"label_source": "sim"}))
    config = PreprocessConfig(frame_size=64, pixel_size=0.001, pixel_size_rule="fixed", standardize_over="frame")
    (path,) = frames.prepare_frames(frames.list_scan_sources([folder]), config, tmp_path / "cache", progress=False)
    with np.load(path) as archive:
        frame, labels, is_grid, padding_value = (archive[k] for k in ("frame", "labels", "is_grid", "padding_value"))
    assert (labels[~is_grid] == IGNORE).all() and (labels[is_grid] != IGNORE).all()  # the cache keeps the truth
    assert np.allclose(frame[~is_grid], padding_value)

    plain = frames.FrameDataset([path], padding_label=BACKGROUND)[0]
    assert np.array_equal(plain[1].numpy(), np.where(is_grid, labels, BACKGROUND))
    assert (plain[1].numpy() != IGNORE).all()
    assert np.array_equal(frames.FrameDataset([path])[0][1].numpy(), labels)  # default: padding stays IGNORE

    rotate_only = frames.Augmentation(rotate=True, scale=0.1, flip=False, noise_std=0.0, dropout=0.0)
    for seed in range(4):
        dataset = frames.FrameDataset([path], augmentation=rotate_only, seed=seed, padding_label=BACKGROUND)
        rotated_frame, rotated_labels = (t.numpy() for t in dataset[0])
        rotated_frame = rotated_frame[0]
        assert (rotated_labels != IGNORE).all()  # what a rotation brings in from beyond the frame is padding
        is_padding = np.isclose(rotated_frame, padding_value, atol=1e-6)
        # a 40 x 30-cell grid scaled by at most 1.1 covers at most 1.21 x its cells (+ a rim of rounding)
        assert is_padding.sum() >= 64 * 64 - 1.21 * is_grid.sum() - 4 * 64
        assert (rotated_labels[is_padding] == BACKGROUND).all()
        assert (rotated_frame[~is_padding] > padding_value + 0.5).all()  # the rest is the lifted bin, far above


def test_a_short_paper_recipe_run_uses_a_fixed_adam_step_and_keeps_the_lowest_validation_loss(tmp_path, caplog):
    from binseg.io.layout import Scan, write_dataset_info, write_scan
    from binseg.network.checkpoint import load_checkpoint
    from binseg.network.torchfile import load_plain_torch_file
    from binseg.training import train

    folder = tmp_path / "toy"
    write_dataset_info(folder, {"name": "toy", "source": "sim"})
    for index in range(7):
        cloud = _toy_cloud(seed=10 + index)
        write_scan(folder, index, Scan(points=cloud.points, labels=cloud.labels, meta={"label_source": "sim"}))
    small = replace(PAPER_PREPROCESS, frame_size=32, pixel_size=0.002)  # VGG16 is heavy: tiny frames
    with caplog.at_level("WARNING"):
        best = train(data=[folder], out=tmp_path / "run", preprocess=small, recipe="paper", epochs=2,
                     hyper={"fc_channels": 8, "base_channels": 8}, batch_size=3, cache_dir=tmp_path / "cache", progress=False,
                     accelerator="cpu")
    assert "without --pretrained-backbone" in caplog.text
    loaded = load_checkpoint(best, arch="fcn8s")
    assert loaded.preprocess == small and loaded.meta["training"]["config"]["recipe"] == "paper"
    assert loaded.meta["training"]["val"]["num_scans"] == 1  # 10 % of 7 scans, rounded
    record = load_plain_torch_file(tmp_path / "run" / "checkpoints" / "last.ckpt", what="ckpt", hint="")
    assert record["lr_schedulers"] == []  # no scheduler
    (state,) = record["optimizer_states"]
    assert [group["lr"] for group in state["param_groups"]] == [1e-5]  # still the first step after 2 epochs
    assert {"exp_avg", "exp_avg_sq"} <= set(next(iter(state["state"].values())))  # Adam's moments
    with open(tmp_path / "run" / "logs" / "version_0" / "metrics.csv") as handle:
        val_losses = [float(row["val_loss"]) for row in csv.DictReader(handle) if row.get("val_loss")]
    assert len(val_losses) == 2 and loaded.meta["best_val_loss"] == pytest.approx(min(val_losses), rel=1e-6)


def test_init_from_inherits_the_start_models_network_and_preprocessing(tmp_path):
    # Fine-tuning the shipped model needs only --init-from: its arch, hyperparameters, input (floor heights and
    # slope), pixel size rule and frame come with it; flags given still change them.
    from binseg.network.build import create_model
    from binseg.network.checkpoint import save_checkpoint

    preprocess = PreprocessConfig(pixel_size=0.0025, pixel_size_rule="auto", frame_size=96, height_input="floor",
                                  input_channels=("height", "slope"))
    hyper = {"base_channels": 4, "levels": 2}
    save_checkpoint(tmp_path / "start.pt", create_model("unet", in_channels=2, **hyper), arch="unet", hyper=hyper,
                    preprocess=preprocess)
    train_config, config = _resolved(["--init-from", str(tmp_path / "start.pt")])
    assert train_config.arch == "unet" and train_config.hyper["base_channels"] == 4 and train_config.hyper["levels"] == 2
    assert config == preprocess
    train_config, config = _resolved(["--init-from", str(tmp_path / "start.pt"), "--frame-size", "64",
                                      "--base-channels", "8"])
    assert config.frame_size == 64 and config.input_channels == ("height", "slope") and config.pixel_size == 0.0025
    assert train_config.hyper == {"base_channels": 8}  # given: the start's other hyperparameters are not merged in
    _, config = _resolved(["--init-from", str(tmp_path / "start.pt"), "--recipe", "realtime"])
    assert config.input_channels == ("height",)  # a recipe named: its preprocessing, as without --init-from
