"""Evaluation metrics against a 4x4 example worked out by hand, and the point-level IoU."""

from __future__ import annotations

import numpy as np
import pytest

from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.evaluation.metrics import (class_accuracy, confusion_matrix, iou_per_class, mean_iou,
                                       mean_pixel_accuracy, pixel_accuracy, point_confusion, summarize_confusion)
from binseg.pipeline import preprocess
from binseg.synthetic import make_toy_scene

# truth (255 = ignore)        prediction
#   0   0   1   1              0   1   1   1
#   0   0   1   1              0   0   1   0
#   0   0   0 255              0   0   1   1
# 255   0   0   0              1   0   0   0
TRUTH = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 0, 255], [255, 0, 0, 0]], np.uint8)
PREDICTION = np.array([[0, 1, 1, 1], [0, 0, 1, 0], [0, 0, 1, 1], [1, 0, 0, 0]], bool)
# 14 counted pixels: truth 0 -> 10 pixels, 8 predicted 0 and 2 predicted 1 ((0,1) and (2,2));
# truth 1 -> 4 pixels, 3 predicted 1 and 1 predicted 0 ((1,3)).


def test_confusion_matrix_by_hand():
    assert confusion_matrix(PREDICTION, TRUTH).tolist() == [[8, 2], [1, 3]]


def test_metrics_by_hand():
    confusion = confusion_matrix(PREDICTION, TRUTH)
    assert pixel_accuracy(confusion) == pytest.approx(11 / 14)
    assert class_accuracy(confusion) == pytest.approx([8 / 10, 3 / 4])
    assert mean_pixel_accuracy(confusion) == pytest.approx((0.8 + 0.75) / 2)
    # background: TP 8, FP 1, FN 2 -> 8/11; workpiece: TP 3, FP 2, FN 1 -> 3/6
    assert iou_per_class(confusion) == pytest.approx([8 / 11, 3 / 6])
    assert mean_iou(confusion) == pytest.approx((8 / 11 + 0.5) / 2)
    summary = summarize_confusion(confusion)
    assert summary["iou"]["workpiece"] == pytest.approx(0.5) and summary["confusion"] == [[8, 2], [1, 3]]


def test_absent_class_is_left_out_of_the_means():
    confusion = confusion_matrix(np.zeros(5, bool), np.zeros(5, np.uint8))
    assert np.isnan(iou_per_class(confusion)[1])
    assert mean_iou(confusion) == 1.0 and mean_pixel_accuracy(confusion) == 1.0
    summary = summarize_confusion(confusion)
    assert summary["iou"]["workpiece"] is None
    empty = confusion_matrix(np.zeros(2, bool), np.full(2, 255, np.uint8))
    assert np.isnan(pixel_accuracy(empty)) and np.isnan(mean_iou(empty))


def test_confusion_errors():
    with pytest.raises(InputError, match="does not match truth shape"):
        confusion_matrix(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(InputError, match="labels must be in 0..1 or 255"):
        confusion_matrix(np.zeros(2, int), np.array([0, 3], np.uint8))


def test_point_confusion_of_the_true_mask_is_perfect():
    cloud = make_toy_scene(seed=3, bin_size=(0.06, 0.05), num_parts=2, part_size=(0.02, 0.01), dropout=0.0)
    prepared = preprocess(cloud, PreprocessConfig(pixel_size=0.002, frame_size=32))
    truth_mask = prepared.frame_labels == 1
    confusion = point_confusion(truth_mask, prepared, cloud.labels)
    # each 2 mm cell holds ~4 points, and cells vote, so a few points on part edges may differ
    assert confusion.sum() == cloud.num_points
    assert mean_iou(confusion) > 0.9
    everything_background = point_confusion(np.zeros_like(truth_mask), prepared, cloud.labels)
    assert everything_background[:, 1].sum() == 0
    assert everything_background[1, 0] == (cloud.labels == 1).sum()
