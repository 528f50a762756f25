"""Evaluation: confusion-matrix metrics per pixel and per point (metrics), and whole-dataset reports
(report.evaluate_model, the `binseg evaluate` command)."""

from binseg.evaluation.metrics import (class_accuracy, confusion_matrix, iou_per_class, mean_iou,
                                       mean_pixel_accuracy, pixel_accuracy, point_confusion, point_truth,
                                       summarize_confusion)

__all__ = ["confusion_matrix", "pixel_accuracy", "class_accuracy", "mean_pixel_accuracy", "iou_per_class",
           "mean_iou", "summarize_confusion", "point_confusion",
           "point_truth"]
