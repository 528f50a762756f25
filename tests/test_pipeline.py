"""The chain on arrays: preprocess() (stages 1-4) and frame_mask_to_labels() (stage 5)."""

from dataclasses import replace

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.pipeline import frame_mask_to_labels, preprocess, split_cloud
from binseg.synthetic import make_toy_scene
from binseg.types import BACKGROUND, IGNORE, WORKPIECE, PointCloud


def test_toy_scene_round_trip_through_the_frame():
    cloud = make_toy_scene(seed=2, bin_size=(0.1, 0.08), num_parts=3, part_size=(0.03, 0.02), spacing=0.002,
                           dropout=0.2)
    prepared = preprocess(cloud, PreprocessConfig(pixel_size=0.002, frame_size=64, fill_kernel=3))
    assert prepared.network_input.shape == (64, 64)
    assert np.isfinite(prepared.filled).all()
    assert prepared.network_input[prepared.is_grid].mean() == pytest.approx(0, abs=1e-5)
    assert (prepared.frame_labels[~prepared.is_grid] == IGNORE).all()
    # The ground-truth frame mask, mapped back, gives each point the label of its cell's highest point.
    labels = frame_mask_to_labels(prepared.frame_labels == WORKPIECE, prepared)
    winners = prepared.depth_map.winner.ravel()[prepared.depth_map.point_cell]
    assert np.array_equal(labels, cloud.labels[winners])
    assert (labels == cloud.labels).mean() > 0.98


def test_grown_frame_round_trip_and_labels():
    # A roi of 0.32 x 0.22 m is 161 x 111 cells at 2 mm (6 mm in a 64 frame: 54 cells); growth keeps 2 mm in the
    # smallest frame of multiples of 32 that holds them, 128 x 192 (rows x cols; the limit is 192). Without a roi
    # (the whole view) the frame does not grow.
    from binseg.pipeline import segment_cloud

    cloud = make_toy_scene(seed=3, bin_size=(0.3, 0.2), num_parts=4, part_size=(0.03, 0.02), spacing=0.002)
    roi = (-0.16, 0.16, -0.11, 0.11)
    base = PreprocessConfig(pixel_size=0.002, pixel_size_rule="auto", frame_size=64, fill_kernel=3, roi=roi)
    assert preprocess(cloud, base).depth_map.grid.pixel_size == 0.006
    grow = replace(base, max_pixel_size=0.002, max_frame_size=192)
    prepared = preprocess(cloud, grow)
    assert prepared.depth_map.grid.pixel_size == 0.002 and prepared.depth_map.grid.shape == (111, 161)
    assert prepared.framing.frame_shape == (128, 192) and prepared.network_input.shape == (128, 192)
    assert prepared.is_grid.sum() == 111 * 161  # nothing cropped
    whole_view = preprocess(cloud, replace(grow, roi=None))
    assert whole_view.framing.frame_shape == (64, 64) and whole_view.depth_map.grid.pixel_size == 0.005
    seen = []

    def truth_logits(batch):  # the frame's own ground truth as logits: what comes back must be each winner's label
        seen.append(batch.shape)
        workpiece = (prepared.frame_labels == WORKPIECE)[None]
        return np.stack([~workpiece, workpiece], axis=1).astype(np.float32)

    result = segment_cloud(cloud, truth_logits, grow, refine_edges=False)
    assert seen == [(1, 1, 128, 192)] and result.frame_mask.shape == (128, 192)
    winners = prepared.depth_map.winner.ravel()[prepared.depth_map.point_cell]
    assert np.array_equal(result.labels, cloud.labels[winners])
    assert (result.labels == cloud.labels).mean() > 0.98


def test_cropped_points_get_background():
    # A 0.1 m long strip at 1 mm is 101 cells; offset floor((64 - 101) / 2) = -19 crops 19 + 18 cells.
    x = np.linspace(0, 0.1, 101, dtype=np.float32)
    points = np.stack([x, np.zeros_like(x), np.ones_like(x)], axis=1)
    prepared = preprocess(PointCloud(points), PreprocessConfig(pixel_size=0.001, pixel_size_rule="fixed",
                                                               frame_size=64, fill_kernel=3))
    assert prepared.framing.offset == (31, -19)
    labels = frame_mask_to_labels(np.ones((64, 64), bool), prepared)
    assert labels[:19].tolist() == [BACKGROUND] * 19 and labels[-18:].tolist() == [BACKGROUND] * 18
    assert (labels[19:83] == WORKPIECE).all()


def test_nan_points_are_background_in_input_order():
    points = np.array([[0, 0, 1], [np.nan, np.nan, np.nan], [0.01, 0.01, 1]], np.float32)
    prepared = preprocess(PointCloud(points), PreprocessConfig(frame_size=32, fill_kernel=3))
    labels = frame_mask_to_labels(np.ones((32, 32), bool), prepared)
    assert labels.tolist() == [WORKPIECE, BACKGROUND, WORKPIECE]
    workpiece, background = split_cloud(points, labels)
    assert len(workpiece) == 2 and len(background) == 0


def test_bad_clouds():
    with pytest.raises(InputError, match="empty cloud"):
        preprocess(PointCloud(np.zeros((0, 3), np.float32)))
    with pytest.raises(InputError, match="at least one finite point"):
        preprocess(PointCloud(np.full((3, 3), np.nan, np.float32)))
    with pytest.raises(TypeError, match="wrap it with PointCloud"):
        preprocess(np.zeros((3, 3), np.float32))
    with pytest.raises(InputError, match=r"points must have shape \(N, 3\), got \(4, 2\)"):
        PointCloud(np.zeros((4, 2)))
    prepared = preprocess(PointCloud(np.zeros((1, 3), np.float32)), PreprocessConfig(frame_size=32, fill_kernel=3))
    with pytest.raises(InputError, match="does not match the frame 32x32"):
        frame_mask_to_labels(np.ones((64, 64), bool), prepared)


def test_config_validation():
    with pytest.raises(InputError, match="not a multiple of 32"):
        PreprocessConfig(frame_size=100)
    with pytest.raises(InputError, match="unknown preprocessing keys"):
        PreprocessConfig.from_json({"pixel_size": 0.001, "colour": "red"})
    assert PreprocessConfig.from_json(PreprocessConfig(frame_size=256).to_json()) == PreprocessConfig(frame_size=256)
    # Frame growth: both limits or neither; records without it read as before (the field is left out).
    assert "max_frame_size" not in PreprocessConfig().to_json()
    grown = PreprocessConfig(frame_size=256, pixel_size=0.002, pixel_size_rule="auto", max_pixel_size=0.004,
                             max_frame_size=416)
    assert PreprocessConfig.from_json(grown.to_json()) == grown
    with pytest.raises(InputError, match="needs both"):
        PreprocessConfig(max_frame_size=416)
    with pytest.raises(InputError, match="at least the frame size 256"):
        PreprocessConfig(frame_size=256, max_pixel_size=0.004, max_frame_size=224)
    with pytest.raises(InputError, match="not a multiple of 32"):
        PreprocessConfig(frame_size=256, max_pixel_size=0.004, max_frame_size=300)
    with pytest.raises(InputError, match="max pixel size must be a positive number"):
        PreprocessConfig(frame_size=256, max_pixel_size=-0.004, max_frame_size=416)
