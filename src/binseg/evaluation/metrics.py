"""Segmentation metrics from a confusion matrix (rows = ground truth, cols = prediction), per pixel of the
frame and per point of the cloud (the labels binseg.pipeline.segment_cloud gives the points). IGNORE-labelled
pixels/points are left out. A class absent from both truth and prediction has an undefined (NaN) IoU and
accuracy, and is left out of the means."""

from __future__ import annotations

import numpy as np

from binseg._checks import InputError
from binseg.types import IGNORE

NUM_CLASSES = 2


def confusion_matrix(prediction: np.ndarray, truth: np.ndarray, *, num_classes: int = NUM_CLASSES,
                     ignore: int = IGNORE) -> np.ndarray:
    """(num_classes, num_classes) int64 counts: [t, p] = elements of true class t predicted as p.

    prediction : any-shape bool/int array of predicted classes. truth : same shape, uint8 labels (ignore
    value left out).

    >>> confusion_matrix(np.array([1, 0, 1, 1]), np.array([1, 0, 0, 255])).tolist()
    [[1, 1], [0, 1]]
    """
    prediction, truth = np.asarray(prediction), np.asarray(truth)
    if prediction.shape != truth.shape:
        raise InputError(f"prediction shape {prediction.shape} does not match truth shape {truth.shape}")
    keep = truth != ignore
    truth_kept = truth[keep].astype(np.int64)
    predicted_kept = prediction[keep].astype(np.int64)
    if truth_kept.size and (truth_kept.max() >= num_classes or predicted_kept.max() >= num_classes
                            or predicted_kept.min() < 0):
        raise InputError(f"labels must be in 0..{num_classes - 1} or {ignore}, got values up to "
                         f"{max(truth_kept.max(), predicted_kept.max())}")
    counts = np.bincount(truth_kept * num_classes + predicted_kept, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denominator > 0, numerator / np.maximum(denominator, 1), np.nan)


def pixel_accuracy(confusion: np.ndarray) -> float:
    """Correct / all counted elements (NaN when nothing was counted)."""
    confusion = np.asarray(confusion)
    return float(_ratio(np.trace(confusion), confusion.sum()))


def class_accuracy(confusion: np.ndarray) -> np.ndarray:
    """(C,) recall of each class: correct / true elements of that class."""
    confusion = np.asarray(confusion)
    return _ratio(np.diag(confusion).astype(np.float64), confusion.sum(axis=1))


def mean_pixel_accuracy(confusion: np.ndarray) -> float:
    """Mean over the classes present in the truth of their accuracy."""
    values = class_accuracy(confusion)
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def iou_per_class(confusion: np.ndarray) -> np.ndarray:
    """(C,) intersection over union: TP / (TP + FP + FN) per class."""
    confusion = np.asarray(confusion)
    true_positive = np.diag(confusion).astype(np.float64)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - true_positive
    return _ratio(true_positive, union)


def mean_iou(confusion: np.ndarray) -> float:
    """The paper's metric: IoU averaged over both classes (the defined ones)."""
    values = iou_per_class(confusion)
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def summarize_confusion(confusion: np.ndarray, class_names=("background", "workpiece")) -> dict:
    """Every metric of one confusion matrix as a JSON-ready dict (NaN -> None)."""
    def clean(value):
        value = float(value)
        return None if np.isnan(value) else value

    return {
        "pixel_accuracy": clean(pixel_accuracy(confusion)),
        "mean_pixel_accuracy": clean(mean_pixel_accuracy(confusion)),
        "class_accuracy": {name: clean(v) for name, v in zip(class_names, class_accuracy(confusion))},
        "iou": {name: clean(v) for name, v in zip(class_names, iou_per_class(confusion))},
        "mean_iou": clean(mean_iou(confusion)),
        "confusion": np.asarray(confusion).astype(int).tolist(),
    }


def point_truth(cloud) -> np.ndarray:
    """(N,) uint8 ground truth of a labelled PointCloud, with IGNORE on its missing (non-finite) points:
    the points whose labels the point metrics count."""
    if cloud.labels is None:
        raise InputError("cloud must carry labels to be evaluated, got a cloud without labels")
    truth = cloud.labels.copy()
    truth[~cloud.is_valid] = IGNORE
    return truth


def point_confusion(frame_mask: np.ndarray, prepared, point_labels: np.ndarray) -> np.ndarray:
    """Confusion of the labels that reach the points (what pose estimation sees).

    frame_mask : (s, s) bool predicted workpiece mask. prepared : the Preprocessed of the cloud.
    point_labels : (N,) uint8 ground truth in input order; IGNORE points are left out. Points that were never
    projected get BACKGROUND, as `segment` labels them (pass IGNORE for missing points: see point_truth).
    """
    from binseg.pipeline import frame_mask_to_labels

    return confusion_matrix(frame_mask_to_labels(frame_mask, prepared), np.asarray(point_labels).reshape(-1))
