"""The optional slope input channel (issue 10, item 1): framing.slope_channel by hand, PreprocessConfig's
input_channels and its records, the same input in training and inference, C-channel networks, the widened
--init-from start, and torch vs onnxruntime on a two-channel model."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.framing import HEIGHT_UNIT_M, SLOPE_CLIP, encode_heights, frame_channels, slope_channel
from binseg.synthetic import make_toy_scene

SLOPE = ("height", "slope")
#: Metric units and the shipped model's 2 mm pixels: one unit (0.1 m) per pixel is a slope of 50 m/m.
UNIT, PIXEL = HEIGHT_UNIT_M, 0.002


def _ramp(shape=(12, 16), *, per_pixel_row=0.0, per_pixel_col=0.0) -> np.ndarray:
    rows, cols = np.indices(shape, dtype=np.float32)
    return (per_pixel_row * rows + per_pixel_col * cols).astype(np.float32)


# --- slope_channel by hand ------------------------------------------------------------------------------------

def test_a_ramp_reads_its_gradient_everywhere_on_the_grid_and_zero_on_padding():
    # 0.5 m/m along the columns: 1 mm per 2 mm pixel = 0.01 units per pixel.
    is_grid = np.zeros((12, 16), bool)
    is_grid[2:10, 3:13] = True
    ramp = np.where(is_grid, _ramp(per_pixel_col=0.01), 7.0).astype(np.float32)  # padding holds junk
    slope = slope_channel(ramp, is_grid, metres_per_unit=UNIT, pixel_size=PIXEL)
    assert slope.dtype == np.float32 and slope.shape == (12, 16)
    assert np.allclose(slope[is_grid], 0.5, atol=1e-5)  # the grid's edge too: one-sided, not the step to 7
    assert (slope[~is_grid] == 0).all()
    # A diagonal ramp, 3 : 4 along rows : columns, |gradient| = 0.01 * 5 / 5 units per pixel = 0.5 m/m.
    diagonal = _ramp(per_pixel_row=0.006, per_pixel_col=0.008)
    assert np.allclose(slope_channel(diagonal, np.ones_like(is_grid), metres_per_unit=UNIT, pixel_size=PIXEL), 0.5,
                       atol=1e-5)


def test_a_flat_frame_is_zero_and_a_step_saturates_at_the_clip():
    is_grid = np.ones((8, 10), bool)
    flat = np.full((8, 10), 1.7, np.float32)
    assert (slope_channel(flat, is_grid, metres_per_unit=UNIT, pixel_size=PIXEL) == 0).all()
    step = np.where(np.arange(10) >= 5, 1.0, 0.0).astype(np.float32)[None].repeat(8, axis=0)  # a 10 cm wall
    slope = slope_channel(step, is_grid, metres_per_unit=UNIT, pixel_size=PIXEL)
    # Central differences put half the step (0.05 m over 2 mm = 25 m/m) on the two columns beside it: clipped.
    assert (slope[:, [4, 5]] == SLOPE_CLIP).all() and (slope[:, [0, 1, 2, 3, 6, 7, 8, 9]] == 0).all()
    # A 1 mm step reads its true 0.25 m/m (below the clip).
    small = slope_channel(step * 0.01, is_grid, metres_per_unit=UNIT, pixel_size=PIXEL)
    assert np.allclose(small[:, [4, 5]], 0.25, atol=1e-6)


def test_central_differences_equal_numpy_gradient_on_a_whole_grid(rng):
    heights = rng.normal(0, 0.02, (9, 11)).astype(np.float32)
    d_row, d_col = np.gradient(heights.astype(np.float64))
    expected = np.minimum(np.hypot(d_row, d_col) * UNIT / PIXEL, SLOPE_CLIP)
    assert np.allclose(slope_channel(heights, np.ones((9, 11), bool), metres_per_unit=UNIT, pixel_size=PIXEL),
                       expected, atol=1e-5)


def test_slope_is_the_same_under_quarter_turns_and_flips(rng):
    heights = np.cumsum(rng.normal(0, 0.003, (14, 14)), axis=0).astype(np.float32)
    is_grid = np.zeros((14, 14), bool)
    is_grid[1:12, 3:14] = True
    slope = slope_channel(heights, is_grid, metres_per_unit=UNIT, pixel_size=PIXEL)
    for move in (np.rot90, lambda a: np.rot90(a, 2), lambda a: np.rot90(a, 3), np.fliplr, np.flipud, np.transpose):
        moved = slope_channel(np.ascontiguousarray(move(heights)), np.ascontiguousarray(move(is_grid)),
                              metres_per_unit=UNIT, pixel_size=PIXEL)
        assert np.allclose(moved, move(slope), atol=1e-6)


def test_a_tilted_floor_measured_from_its_plane_is_flat_and_a_box_on_it_is_not():
    # A floor rising 5 % along x (2.9 degrees) with a 20 mm box on it, 2 mm pixels, floor plane as the base.
    rows, cols = np.indices((32, 32), dtype=np.float32)
    floor = (0.05 * cols * PIXEL).astype(np.float32)
    heights = floor.copy()
    heights[10:20, 10:20] += 0.02
    is_grid = np.ones((32, 32), bool)
    encoded, reference = encode_heights(heights, is_grid, "floor", pixel_size=PIXEL, floor=floor)
    slope = slope_channel(encoded, is_grid, metres_per_unit=reference["scale_m"], pixel_size=PIXEL)
    is_box_edge = np.zeros_like(is_grid)
    is_box_edge[9:21, 9:21] = True
    is_box_edge[11:19, 11:19] = False
    assert np.abs(slope[~is_box_edge]).max() < 1e-4  # floor and box top: flat above the floor plane
    assert (slope[is_box_edge & (slope > 0)] == SLOPE_CLIP).any()
    # The same heights measured from their median (relative) keep the 5 % tilt.
    relative, reference = encode_heights(heights, is_grid, "relative")
    tilted = slope_channel(relative, is_grid, metres_per_unit=reference["scale_m"], pixel_size=PIXEL)
    assert np.allclose(tilted[~is_box_edge], 0.05, atol=1e-4)


def test_standardized_heights_give_the_metric_slope_with_their_standard_deviation():
    ramp = _ramp((16, 16), per_pixel_col=0.001)  # metres: 0.5 m/m at 2 mm pixels
    is_grid = np.ones((16, 16), bool)
    encoded, reference = encode_heights(ramp, is_grid, "standardized")
    slope = slope_channel(encoded, is_grid, metres_per_unit=reference["scale_m"], pixel_size=PIXEL)
    assert np.allclose(slope, 0.5, atol=1e-4)


def test_frame_channels_stacks_heights_and_slope_and_computes_nothing_by_default():
    encoded = _ramp((8, 8), per_pixel_row=0.01)
    is_grid = np.ones((8, 8), bool)
    alone = frame_channels(encoded, is_grid, ("height",), metres_per_unit=UNIT, pixel_size=PIXEL)
    assert alone.shape == (1, 8, 8) and np.shares_memory(alone, encoded)
    both = frame_channels(encoded, is_grid, SLOPE, metres_per_unit=UNIT, pixel_size=PIXEL)
    assert both.shape == (2, 8, 8) and both.dtype == np.float32
    assert np.array_equal(both[0], encoded) and np.allclose(both[1], 0.5, atol=1e-5)


def test_bad_slope_input():
    with pytest.raises(InputError, match="frame shape"):
        slope_channel(np.zeros((4, 4), np.float32), np.ones((4, 5), bool), metres_per_unit=UNIT, pixel_size=PIXEL)
    with pytest.raises(InputError, match="must be positive"):
        slope_channel(np.zeros((4, 4), np.float32), np.ones((4, 4), bool), metres_per_unit=UNIT, pixel_size=0.0)


# --- PreprocessConfig ---------------------------------------------------------------------------------------

def test_input_channels_are_checked_and_travel_in_the_preprocessing_record():
    assert PreprocessConfig().input_channels == ("height",)
    assert PreprocessConfig(input_channels=["height", "slope"]).input_channels == SLOPE
    assert PreprocessConfig(input_channels="height,slope").input_channels == SLOPE
    for bad in (("slope",), ("height", "normals"), (), ("height", "slope", "slope")):
        with pytest.raises(InputError, match="input channels must be height or height,slope, got"):
            PreprocessConfig(input_channels=bad)
    with pytest.raises(InputError, match="must be a list of channel names"):
        PreprocessConfig(input_channels=3)
    # The default is left out of the record (records written before the field existed read the same).
    assert "input_channels" not in PreprocessConfig().to_json()
    config = PreprocessConfig(frame_size=64, input_channels=SLOPE)
    assert config.to_json()["input_channels"] == ["height", "slope"]
    assert PreprocessConfig.from_json(config.to_json()) == config
    assert PreprocessConfig.from_json({"frame_size": 64}).input_channels == ("height",)


def test_cli_flag_sets_the_input_channels():
    import argparse

    from binseg.cli_args import add_preprocess_arguments, preprocess_config_from_args

    parser = argparse.ArgumentParser()
    add_preprocess_arguments(parser)
    assert preprocess_config_from_args(parser.parse_args([])).input_channels == ("height",)
    args = parser.parse_args(["--input-channels", "height,slope"])
    assert preprocess_config_from_args(args).input_channels == SLOPE


def test_preprocess_builds_the_slope_from_the_encoded_frame_and_its_pixel_size():
    from binseg.pipeline import preprocess

    cloud = make_toy_scene(seed=2, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003, num_parts=2,
                           part_size=(0.016, 0.01))
    base = PreprocessConfig(frame_size=64, pixel_size=0.001, pixel_size_rule="fixed", height_input="relative")
    plain = preprocess(cloud, base)
    assert plain.network_channels.shape == (1, 64, 64) and np.array_equal(plain.network_channels[0],
                                                                           plain.network_input)
    prepared = preprocess(cloud, PreprocessConfig(**{**base.to_json(), "input_channels": SLOPE}))
    assert np.array_equal(prepared.network_input, plain.network_input)
    assert prepared.network_channels.shape == (2, 64, 64)
    expected = slope_channel(plain.network_input, plain.is_grid, metres_per_unit=HEIGHT_UNIT_M, pixel_size=0.001)
    assert np.array_equal(prepared.network_channels[1], expected)
    assert expected[plain.is_grid].max() == SLOPE_CLIP and (expected[~plain.is_grid] == 0).all()


# --- networks and checkpoints -------------------------------------------------------------------------------

torch = pytest.importorskip("torch")


def _with_moved_statistics(model):
    """The model in eval mode with BatchNorm statistics that are not the initial 0 / 1 (as a trained one)."""
    generator = torch.Generator().manual_seed(3)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(torch.randn(module.running_mean.shape, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(module.running_var.shape, generator=generator) + 0.5)
    return model.eval()


@pytest.mark.parametrize("arch, hyper", [("unet", {"base_channels": 4, "levels": 2}),
                                         ("unet", {"base_channels": 4, "levels": 3, "stem_stride": 2}),
                                         ("fcn8s", {"fc_channels": 8, "base_channels": 4})])
def test_a_widened_model_gives_the_height_only_models_logits_whatever_the_slope(arch, hyper):
    from binseg.network.build import create_model, input_channels_of, widen_input

    torch.manual_seed(0)
    narrow = _with_moved_statistics(create_model(arch, **hyper))
    wide = create_model(arch, in_channels=2, **hyper)
    assert input_channels_of(narrow) == 1 and input_channels_of(wide) == 2
    wide.load_state_dict(widen_input(narrow.state_dict(), arch=arch, in_channels=2))
    wide.eval()
    generator = torch.Generator().manual_seed(1)
    heights = torch.randn((2, 1, 64, 64), generator=generator)
    slope = torch.rand((2, 1, 64, 64), generator=generator) * SLOPE_CLIP
    with torch.no_grad():
        before, after = narrow(heights), wide(torch.cat([heights, slope], dim=1))
    assert after.shape == (2, 2, 64, 64)
    assert torch.allclose(before, after, atol=1e-6, rtol=0), float((before - after).abs().max())


def test_pcnn_and_in_channels_as_a_hyperparameter_are_refused():
    from binseg.network.build import create_model, resolve_hyper

    with pytest.raises(InputError, match="arch 'pcnn' .* takes the height channel only, got 2 input channels"):
        create_model("pcnn", in_channels=2)
    with pytest.raises(InputError, match="in_channels is not a hyperparameter"):
        resolve_hyper("unet", in_channels=2)
    with pytest.raises(InputError, match="in_channels must be a positive integer"):
        create_model("unet", in_channels=0)


def test_predict_logits_refuses_a_batch_with_the_wrong_number_of_channels():
    from binseg.network.build import create_model
    from binseg.network.predict import predict_logits

    model = create_model("unet", in_channels=2, base_channels=4, levels=2)
    assert predict_logits(model, np.zeros((1, 2, 32, 32), np.float32)).shape == (1, 2, 32, 32)
    with pytest.raises(InputError, match=r"network input must have shape \(B, 2, s, s\), got \(1, 1, 32, 32\)"):
        predict_logits(model, np.zeros((1, 1, 32, 32), np.float32))
    with pytest.raises(InputError, match=r"must have shape \(B, 2, s, s\), got \(32, 32\)"):
        predict_logits(model, np.zeros((32, 32), np.float32))


def test_checkpoints_keep_the_input_channels_and_old_ones_read_as_height(tmp_path):
    from binseg.network.build import create_model
    from binseg.network.checkpoint import load_checkpoint, save_checkpoint

    hyper = {"base_channels": 4, "levels": 2}
    config = PreprocessConfig(frame_size=64, input_channels=SLOPE)
    path = save_checkpoint(tmp_path / "two.pt", create_model("unet", in_channels=2, **hyper), arch="unet",
                           hyper=hyper, preprocess=config)
    loaded = load_checkpoint(path)
    assert loaded.preprocess == config and loaded.model.stem[0].in_channels == 2
    # A checkpoint written before the field existed has no "input_channels" in its preprocessing record.
    old = save_checkpoint(tmp_path / "old.pt", create_model("unet", **hyper), arch="unet", hyper=hyper,
                          preprocess=PreprocessConfig(frame_size=64))
    record = torch.load(old, weights_only=True)
    assert "input_channels" not in record["preprocess"] and "in_channels" not in record["hyper"]
    assert load_checkpoint(old).preprocess.input_channels == ("height",)
    # A record whose preprocessing names two channels for a one-channel first layer is refused.
    torch.save({**record, "preprocess": {**record["preprocess"], "input_channels": ["height", "slope"]}},
               tmp_path / "edited.pt")
    with pytest.raises(InputError, match="has a first layer for 1 input channels, but its preprocessing names 2"):
        load_checkpoint(tmp_path / "edited.pt")
    torch.save({**record, "hyper": {**record["hyper"], "in_channels": 2}}, tmp_path / "hyper.pt")
    with pytest.raises(InputError, match="in_channels is not a hyperparameter"):
        load_checkpoint(tmp_path / "hyper.pt")
    with pytest.raises(InputError, match="the model takes 2 input channels, but preprocess names 1"):
        save_checkpoint(tmp_path / "bad.pt", create_model("unet", in_channels=2, **hyper), arch="unet", hyper=hyper,
                        preprocess=PreprocessConfig(frame_size=64))


def test_torch_and_onnx_give_the_same_labels_for_a_two_channel_model(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from binseg.network.build import create_model
    from binseg.network.checkpoint import load_checkpoint, save_checkpoint
    from binseg.network.export import OnnxModel, export_onnx
    from binseg.segment import Segmenter

    torch.manual_seed(2)
    hyper = {"base_channels": 4, "levels": 2}
    config = PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=64, fill_kernel=3,
                              height_input="relative", input_channels=SLOPE)
    path = save_checkpoint(tmp_path / "two.pt", create_model("unet", in_channels=2, **hyper), arch="unet",
                           hyper=hyper, preprocess=config)
    loaded = load_checkpoint(path)
    onnx_path = export_onnx(loaded, tmp_path / "two.onnx")
    runner = OnnxModel(onnx_path)
    assert runner.preprocess == config and runner.in_channels == 2
    with pytest.raises(InputError, match=r"must have shape \(B, 2, s, s\)"):
        runner.predict_logits(np.zeros((1, 1, 64, 64), np.float32))
    cloud = make_toy_scene(seed=4, bin_size=(0.1, 0.08), num_parts=3, part_size=(0.03, 0.02), spacing=0.0015)
    results = {backend: Segmenter.from_loaded(loaded, backend=backend, localize=False).segment(cloud.points)
               for backend in ("torch", "onnx")}
    from_file = Segmenter.load(onnx_path, backend="onnx", localize=False).segment(cloud.points)
    torch_logits, onnx_logits = results["torch"].frame_logits, results["onnx"].frame_logits
    assert np.allclose(torch_logits, onnx_logits, atol=1e-4)
    # The slope channel reaches the network: the same frames without it give other logits.
    heights_only = np.stack([results["torch"].prepared.network_channels[0], np.zeros((64, 64), np.float32)])
    assert not np.allclose(runner.predict_logits(heights_only[None])[0], onnx_logits, atol=1e-3)
    margin = np.abs(torch_logits[1] - torch_logits[0])
    assert (margin > 1e-3).mean() > 0.9  # labels could differ only at near-ties, which are few
    decided = margin.ravel() > 1e-3
    assert np.array_equal(results["torch"].frame_mask.ravel()[decided], results["onnx"].frame_mask.ravel()[decided])
    assert np.array_equal(results["torch"].labels, results["onnx"].labels)
    assert np.array_equal(from_file.labels, results["onnx"].labels)


# --- training -----------------------------------------------------------------------------------------------

#: 60 x 60 mm bins at 1 mm: every scan fits a 64-pixel frame (as tests/test_training.py).
TRAIN_PREPROCESS = PreprocessConfig(frame_size=64, pixel_size_rule="fixed", height_input="relative")
TRAIN_SLOPE = PreprocessConfig(**{**TRAIN_PREPROCESS.to_json(), "input_channels": SLOPE})
HYPER = {"base_channels": 4, "levels": 2}


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    from binseg.io.layout import Scan, write_dataset_info, write_scan

    folder = tmp_path_factory.mktemp("toy") / "train"
    write_dataset_info(folder, {"name": folder.name, "source": "sim"})
    for index in range(6):
        cloud = make_toy_scene(seed=index, bin_size=(0.06, 0.06), wall_height=0.02, wall_thickness=0.003,
                               num_parts=3, part_size=(0.016, 0.01), dropout=0.1)
        write_scan(folder, index, Scan(points=cloud.points, labels=cloud.labels, meta={"label_source": "sim"}))
    return folder


def test_training_items_are_the_inference_input_and_share_the_height_cache(toy_dataset, tmp_path):
    pytest.importorskip("lightning")
    from binseg.io.layout import read_scan
    from binseg.pipeline import preprocess
    from binseg.training import dataset as frames
    from binseg.types import PointCloud

    sources = frames.list_scan_sources([toy_dataset])[:2]
    paths = frames.prepare_frames(sources, TRAIN_SLOPE, tmp_path, progress=False)
    assert paths == frames.prepare_frames(sources, TRAIN_PREPROCESS, tmp_path, progress=False)  # one cache
    scan = read_scan(sources[0].folder)
    expected = preprocess(PointCloud(scan.flat_points, labels=scan.flat_labels), TRAIN_SLOPE)
    item, labels = frames.FrameDataset(paths, input_channels=SLOPE)[0]
    assert item.shape == (2, 64, 64) and item.dtype == torch.float32
    assert np.array_equal(item.numpy(), expected.network_channels)  # training sees what inference sees
    alone, _ = frames.FrameDataset(paths)[0]
    assert np.array_equal(alone.numpy(), expected.network_channels[:1])
    # Augmented and cropped: still (C, c, c), the slope recomputed from the augmented heights.
    augmented = frames.FrameDataset(paths, input_channels=SLOPE, crop_size=32, augmentation=frames.Augmentation(
        noise_std=0.0, dropout=0.0, tilt=0.3), seed=1)
    item, labels = augmented[1]
    assert item.shape == (2, 32, 32) and labels.shape == (32, 32)
    assert (item[1] >= 0).all() and (item[1] <= SLOPE_CLIP).all()


def test_a_cache_entry_without_the_pixel_size_is_rebuilt_for_the_slope_only(toy_dataset, tmp_path):
    pytest.importorskip("lightning")
    from binseg.training import dataset as frames

    source = frames.list_scan_sources([toy_dataset])[:1]
    (path,) = frames.prepare_frames(source, TRAIN_PREPROCESS, tmp_path, progress=False)
    with np.load(path) as archive:
        arrays = {name: archive[name] for name in archive.files}
    assert float(arrays["pixel_size"]) == 0.001 and float(arrays["scale_m"]) == HEIGHT_UNIT_M
    old = {name: arrays[name] for name in ("frame", "labels", "is_grid", "padding_value")}  # a CACHE_VERSION 2 entry
    np.savez(path, **old)
    stamp = path.stat().st_mtime_ns
    assert frames.prepare_frames(source, TRAIN_PREPROCESS, tmp_path, progress=False) == [path]
    assert path.stat().st_mtime_ns == stamp  # still serves the height channel as it is
    frames.prepare_frames(source, TRAIN_SLOPE, tmp_path, progress=False)
    with np.load(path) as archive:
        assert set(archive.files) == set(arrays) and np.array_equal(archive["frame"], arrays["frame"])


def test_rotation_does_not_make_a_wall_of_the_grid_edge():
    from binseg.training import dataset as frames

    frame = np.zeros((64, 64), np.float32)
    is_grid = np.zeros((64, 64), bool)
    is_grid[8:56, 4:60] = True
    frame[is_grid] = 2.0  # a plateau 20 cm above the padding's 0
    labels = np.where(is_grid, 0, 255).astype(np.uint8)
    rotate = frames.Augmentation(scale=0.1, noise_std=0.0, dropout=0.0)
    for seed in range(4):
        out, out_labels, slope_grid, _ = frames.augment_frame_and_grid(frame, labels, is_grid,
                                                                    np.random.default_rng(seed), rotate)
        same, same_labels = frames.augment_frame(frame, labels, is_grid, np.random.default_rng(seed), rotate)
        assert np.array_equal(out, same) and np.array_equal(out_labels, same_labels)
        assert slope_grid.sum() > 0.9 * (out_labels != 255).sum() and not (slope_grid & (out_labels == 255)).any()
        slope = slope_channel(out, slope_grid, metres_per_unit=UNIT, pixel_size=PIXEL)
        assert slope.max() == 0  # the blend of plateau and padding at the rotated edge is not a slope
        # Without the mask the rotated edge would read as a ring of saturated slope.
        assert (slope_channel(out, out_labels != 255, metres_per_unit=UNIT, pixel_size=PIXEL) == SLOPE_CLIP).sum() > 50


def test_a_two_channel_run_trains_and_a_height_model_starts_it_unchanged(toy_dataset, tmp_path):
    pytest.importorskip("lightning")
    from binseg.network.build import create_model
    from binseg.network.checkpoint import load_checkpoint, save_checkpoint
    from binseg.training import train

    torch.manual_seed(5)
    start = create_model("unet", **HYPER)
    save_checkpoint(tmp_path / "start.pt", start, arch="unet", hyper=HYPER, preprocess=TRAIN_PREPROCESS)
    options = dict(data=[toy_dataset], cache_dir=tmp_path / "cache", progress=False, epochs=1, batch_size=3,
                   hyper=HYPER, augment=False, context=False)
    best = train(out=tmp_path / "tuned", preprocess=TRAIN_SLOPE, learning_rate=1e-12,
                 init_from=tmp_path / "start.pt", **options)
    tuned = load_checkpoint(best)
    assert tuned.preprocess.input_channels == SLOPE and tuned.model.stem[0].in_channels == 2
    weight, old = tuned.model.stem[0].weight.detach(), start.stem[0].weight.detach()
    assert torch.allclose(weight[:, :1], old, atol=1e-6) and weight[:, 1:].abs().max() < 1e-6
    for name, tensor in start.state_dict().items():
        if tensor.is_floating_point() and "running" not in name and name != "stem.0.weight":
            assert torch.allclose(tuned.model.state_dict()[name], tensor, atol=1e-6), name
    # A fresh two-channel run with augmentation (the slope recomputed after rotation, tilt, noise) writes a
    # model that loads and segments two-channel frames.
    fresh = load_checkpoint(train(out=tmp_path / "fresh", preprocess=TRAIN_SLOPE, learning_rate=3e-3,
                                  **dict(options, augment=True)))
    assert fresh.preprocess == TRAIN_SLOPE and fresh.model.stem[0].in_channels == 2
    # The other way round is refused, naming both.
    with pytest.raises(InputError, match="takes input channels height,slope, this run height; pass "
                                         "--input-channels height,slope"):
        train(out=tmp_path / "narrow", preprocess=TRAIN_PREPROCESS, learning_rate=1e-3, init_from=best, **options)


def test_the_slope_of_a_zoomed_frame_is_taken_over_the_ground_its_pixels_span(tmp_path):
    from binseg.training import dataset as frames

    size, rise = 96, 0.3  # a bowl whose sides rise 0.3 m per metre in every direction
    rows, cols = np.mgrid[:size, :size] - (size - 1) / 2
    frame = (rise * np.hypot(rows, cols) * PIXEL / UNIT).astype(np.float32)
    path = tmp_path / "bowl.npz"
    np.savez(path, frame=frame, labels=np.zeros((size, size), np.uint8), is_grid=np.ones((size, size), bool),
             padding_value=np.float32(0.0), pixel_size=np.float64(PIXEL), scale_m=np.float64(UNIT))
    zoom_only = frames.Augmentation(rotate=False, scale=0.3, flip=False, noise_std=0.0, dropout=0.0, gain=0.0,
                                    tilt=0.0)
    data = frames.FrameDataset([path], augmentation=zoom_only, input_channels=SLOPE)
    ring = (np.hypot(rows, cols) > 8) & (np.hypot(rows, cols) < 28)  # inside the frame at every zoom drawn
    uncorrected = []
    for seed in range(6):
        data.seed = seed
        channels, _ = data[0]
        heights, slope = channels[0].numpy(), channels[1].numpy()
        assert np.median(slope[ring]) == pytest.approx(rise, rel=0.03)
        uncorrected.append(np.median(slope_channel(heights, np.ones_like(ring), metres_per_unit=UNIT,
                                                   pixel_size=PIXEL)[ring]))
    # Over the unzoomed pixel size the same frames read 0.3 / zoom: the draws did zoom.
    assert max(uncorrected) > 1.1 * rise and min(uncorrected) < 0.9 * rise
