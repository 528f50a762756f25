"""The paper's class-mean cross-entropy (training/losses.py) against sums computed by hand: each class's
mean over its own pixels, averaged over the classes present. A class with no pixel in the batch (common
with --crop-size: a crop of background only) is left out, not counted as a zero loss."""

import math

import pytest

torch = pytest.importorskip("torch")

from binseg.training.losses import class_mean_cross_entropy  # noqa: E402
from binseg.types import IGNORE  # noqa: E402


def _cross_entropy(background_logit: float, workpiece_logit: float, target: int) -> float:
    logits = (background_logit, workpiece_logit)
    return math.log(math.exp(logits[0]) + math.exp(logits[1])) - logits[target]


def test_a_class_absent_from_the_batch_is_left_out_of_the_mean():
    logits = torch.tensor([[1.0, -1.0], [2.0, 0.0], [0.0, 0.0]])
    target = torch.tensor([0, 0, IGNORE])  # background only: no workpiece pixel
    expected = (_cross_entropy(1.0, -1.0, 0) + _cross_entropy(2.0, 0.0, 0)) / 2  # not half of it
    assert class_mean_cross_entropy(logits, target).item() == pytest.approx(expected, rel=1e-6)


def test_both_classes_present_weigh_equally_whatever_their_size():
    logits = torch.tensor([[1.0, 0.0], [0.0, 3.0], [0.5, 0.5], [2.0, -2.0]])
    target = torch.tensor([0, 1, 1, 1])
    background = _cross_entropy(1.0, 0.0, 0)
    workpiece = (_cross_entropy(0.0, 3.0, 1) + _cross_entropy(0.5, 0.5, 1) + _cross_entropy(2.0, -2.0, 1)) / 3
    assert class_mean_cross_entropy(logits, target).item() == pytest.approx((background + workpiece) / 2, rel=1e-6)


def test_frames_with_an_absent_class_follow_the_same_rule():
    # (B, 2, s, s) frames: one 1x2 frame, workpiece only.
    logits = torch.tensor([[[[0.0, 1.0]], [[1.0, 0.0]]]])  # background logits [0, 1], workpiece [1, 0]
    target = torch.tensor([[[1, 1]]])
    expected = (_cross_entropy(0.0, 1.0, 1) + _cross_entropy(1.0, 0.0, 1)) / 2
    assert class_mean_cross_entropy(logits, target).item() == pytest.approx(expected, rel=1e-6)
