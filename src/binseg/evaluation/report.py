"""Whole-dataset evaluation of a model: every scan goes through binseg.pipeline.segment_cloud, the one path
`segment` takes (the model's own preprocessing, the network, the decision rule, back to the points); per-scan
and overall pixel and point metrics, timings, and overlay pictures of the worst scans.
evaluate_model -> dict; write_report -> files."""

from __future__ import annotations

import heapq
import logging
import time
from pathlib import Path

import numpy as np

from binseg._checks import InputError
from binseg.evaluation.metrics import confusion_matrix, point_truth, summarize_confusion
from binseg.types import CLASS_NAMES

log = logging.getLogger(__name__)
ERROR_RGB = {"false_positive": (240, 60, 40), "false_negative": (40, 120, 250)}


def _error_picture(filled: np.ndarray, truth: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """Grey heights; red = predicted workpiece that is background, blue = missed workpiece (+y up)."""
    from binseg.pictures import gray_depth

    picture = gray_depth(filled, flip_y=False)
    picture[(prediction == 1) & (truth == 0)] = ERROR_RGB["false_positive"]
    picture[(prediction == 0) & (truth == 1)] = ERROR_RGB["false_negative"]
    return picture[::-1].copy()


def evaluate_model(model, data: list[Path], *, num_worst: int = 4, progress: bool = True) -> tuple[dict, list]:
    """Evaluate a model on labelled dataset folders.

    model : a binseg.segment.Segmenter, or a LoadedModel (run with the default backend, as `segment` runs it).
    Returns (report, worst): report is JSON-ready (overall metrics, per_scan list, timings); worst is a list of
    (scan key, mean IoU, (rows, cols, 3) uint8 picture: truth | prediction | errors) for the num_worst scans
    with the lowest point-level mean IoU.
    """
    from tqdm import tqdm

    from binseg.pictures import overlay_labels, side_by_side
    from binseg.segment import Segmenter
    from binseg.training.dataset import list_scan_sources

    if isinstance(num_worst, bool) or int(num_worst) != num_worst or num_worst < 0:
        raise InputError(f"--worst must be a whole number >= 0 of overlay pictures, got {num_worst!r}; "
                         "pass 0 for none")

    segmenter = model if isinstance(model, Segmenter) else Segmenter.from_loaded(model)
    config = segmenter.preprocess_config
    sources = list_scan_sources([Path(d) for d in data])
    size = config.frame_size
    channels = len(config.input_channels)
    segmenter._predict_logits(np.zeros((1, channels, size, size), np.float32))  # warm-up, kept out of the timings
    pixel_total, point_total = np.zeros((2, 2), np.int64), np.zeros((2, 2), np.int64)
    per_scan, worst, timings = [], [], []
    for order, source in enumerate(tqdm(sources, desc="evaluating", unit="scan", disable=not progress)):
        scan = source.read()
        if scan.labels is None:
            raise InputError(f"scan {source.key} has no labels; evaluation needs ground truth for every scan")
        cloud = scan.to_cloud()
        result = segmenter.segment(cloud, track=False)  # each scan judged on its own detection
        prepared = result.prepared
        timings.append([result.timings_ms[k] / 1e3 for k in ("project", "fill", "frame", "network", "back_map")])

        pixel_confusion = confusion_matrix(result.frame_mask, prepared.frame_labels)
        point_confusion = confusion_matrix(result.labels.reshape(-1), point_truth(cloud))
        pixel_total += pixel_confusion
        point_total += point_confusion
        pixel, point = summarize_confusion(pixel_confusion), summarize_confusion(point_confusion)
        per_scan.append({"scan": source.key, "mean_iou": pixel["mean_iou"], "iou": pixel["iou"],
                         "pixel_accuracy": pixel["pixel_accuracy"], "point_mean_iou": point["mean_iou"],
                         "point_iou": point["iou"], "ms": round(sum(timings[-1]) * 1e3, 2),
                         "pixel_size_m": prepared.depth_map.grid.pixel_size})
        score = point["mean_iou"] if point["mean_iou"] is not None else 1.0
        if num_worst > 0:
            cell_prediction = result.cell_mask.astype(np.uint8)
            if len(worst) < num_worst or -score > worst[0][0]:
                picture = side_by_side([overlay_labels(prepared.filled, prepared.cell_labels),
                                        overlay_labels(prepared.filled, cell_prediction),
                                        _error_picture(prepared.filled, prepared.cell_labels, cell_prediction)])
                entry = (-score, order, source.key, picture)
                (heapq.heappush if len(worst) < num_worst else heapq.heapreplace)(worst, entry)
    seconds = np.asarray(timings).reshape(-1, 5)
    seconds = np.stack([seconds[:, :3].sum(axis=1), seconds[:, 3], seconds[:, 4]], axis=1)
    class_names = tuple(segmenter.info.get("class_names", CLASS_NAMES))
    pixel, point = summarize_confusion(pixel_total, class_names), summarize_confusion(point_total, class_names)
    report = {
        "model": segmenter.info.get("path"), "arch": segmenter.info.get("arch"),
        "hyper": segmenter.info.get("hyper"), "backend": segmenter.backend, "preprocess": config.to_json(),
        "localize": segmenter.localize, "decision_margin": segmenter.decision_margin,
        **segmenter.prior.to_meta(),
        "data": [str(d) for d in data], "num_scans": len(sources),
        **{key: pixel[key] for key in ("pixel_accuracy", "mean_pixel_accuracy", "class_accuracy", "iou", "mean_iou",
                                       "confusion")},
        "point_accuracy": point["pixel_accuracy"], "point_iou": point["iou"], "point_mean_iou": point["mean_iou"],
        "point_confusion": point["confusion"],
        "mean_iou_scan_average": float(np.mean([s["mean_iou"] for s in per_scan if s["mean_iou"] is not None])),
        "ms_per_scan": round(float(seconds.sum(axis=1).mean() * 1e3), 2),
        "ms_per_scan_median": round(float(np.median(seconds.sum(axis=1)) * 1e3), 2),
        "ms_breakdown": {name: round(float(seconds[:, i].mean() * 1e3), 2)
                         for i, name in enumerate(("preprocess", "network", "labels_to_points"))},
        "metric_notes": "pixel metrics over frame pixels with a label (IGNORE and padding left out); point metrics "
                        "over the labelled points with finite coordinates, with the labels `segment` writes "
                        "(points outside the grid count as background); overall = from the summed confusion "
                        "matrices",
        "per_scan": per_scan,
    }
    ordered = sorted(worst, key=lambda item: (item[0], -item[1]), reverse=True)
    return report, [(key, -negative, picture) for negative, _, key, picture in ordered]


def report_paths(out: Path) -> tuple[Path, Path, Path]:
    """REPORT -> (REPORT.json, REPORT.md, REPORT_worst/); a .json or .md suffix on out is dropped."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".json", ".md") else out
    return stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".md"), stem.with_name(stem.name + "_worst")


def _percent(value) -> str:
    return "n/a" if value is None else f"{100 * value:.2f}"


def report_markdown(report: dict, pictures: list[str]) -> str:
    names = list(report["iou"])
    lines = [f"# Evaluation of `{report['model']}` ({report['arch']})", "",
             f"{report['num_scans']} scans from {', '.join(report['data'])}; frame {report['preprocess']['frame_size']}, "
             f"pixel size rule {report['preprocess']['pixel_size_rule']} ({report['preprocess']['pixel_size'] * 1000:g} mm)"
             + (f", frames grown up to {report['preprocess']['max_frame_size']} where pixels would exceed "
                f"{report['preprocess']['max_pixel_size'] * 1000:g} mm" if report['preprocess'].get('max_frame_size') else "")
             + ".",
             "", "| metric | pixels (frame) | points (cloud) |", "|---|---|---|",
             f"| mean IoU (paper) | {_percent(report['mean_iou'])} % | {_percent(report['point_mean_iou'])} % |"]
    for name in names:
        lines.append(f"| IoU {name} | {_percent(report['iou'][name])} % | {_percent(report['point_iou'][name])} % |")
    lines += [f"| accuracy | {_percent(report['pixel_accuracy'])} % | {_percent(report['point_accuracy'])} % |",
              f"| mean class accuracy | {_percent(report['mean_pixel_accuracy'])} % | |",
              "", f"Time per scan (preprocess + network + labels to points): {report['ms_per_scan']} ms mean, "
                  f"{report['ms_per_scan_median']} ms median; breakdown {report['ms_breakdown']} ms.", "",
              "Confusion matrix (rows truth, columns prediction; background, workpiece): pixels "
              f"{report['confusion']}, points {report['point_confusion']}.", "",
              "## Worst scans (truth | prediction | errors: red false workpiece, blue missed workpiece)", ""]
    lines += [f"![{Path(p).stem}]({p})" for p in pictures]
    lines += ["", "## Per scan (worst first)", "", "| scan | mean IoU | point mean IoU | IoU workpiece | ms |",
              "|---|---|---|---|---|"]
    for scan in sorted(report["per_scan"], key=lambda s: s["point_mean_iou"] if s["point_mean_iou"] is not None else 1):
        lines.append(f"| {scan['scan']} | {_percent(scan['mean_iou'])} | {_percent(scan['point_mean_iou'])} | "
                     f"{_percent(scan['iou'].get(names[-1]))} | {scan['ms']} |")
    return "\n".join(lines) + "\n"


def write_report(out: Path, report: dict, worst: list) -> tuple[Path, Path]:
    """Pictures first, then REPORT.md, then REPORT.json (its presence means the report is complete)."""
    from binseg.io.atomic import atomic_write_bytes, atomic_write_json
    from binseg.pictures import write_png

    json_path, md_path, picture_dir = report_paths(out)
    names = []
    for rank, (key, _, picture) in enumerate(worst):
        path = picture_dir / f"{rank:02d}_{key.replace('/', '_')}.png"
        write_png(path, picture)
        names.append(f"{picture_dir.name}/{path.name}")
    atomic_write_bytes(md_path, report_markdown(report, names).encode())
    atomic_write_json(json_path, {**report, "worst_pictures": names})
    return json_path, md_path
