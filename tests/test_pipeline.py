"""The chain on arrays: preprocess() (stages 1-4) and frame_mask_to_labels() (stage 5)."""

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
