"""`binseg pose SCAN --workpiece CAD --out DIR [--segment | --no-segment]`: scan in, poses out."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    parser = subparsers.add_parser("pose", help="find the poses of a CAD workpiece in a scan (segmenting it first)")
    parser.add_argument("scan", type=Path, help="point-cloud file (z up, metres unless --scan-units)")
    parser.add_argument("--workpiece", type=Path, required=True, help="CAD file of the part (STL, OBJ, PLY, OFF)")
    parser.add_argument("--units", choices=("m", "cm", "mm", "inch"), default="mm", help="units of the CAD file (default mm)")
    parser.add_argument("--scan-units", choices=("m", "cm", "mm", "inch"), default="m", help="units of the scan (default m)")
    parser.add_argument("--out", type=Path, required=True, help="output folder: poses.json, poses.png, part_NN.ply")
    parser.add_argument("--segment", action=argparse_bool(), default=True,
                        help="segment with the model first (default; --no-segment searches the whole cloud)")
    parser.add_argument("--model", type=Path, default=None, help="segmentation model (default: the shipped one)")
    parser.add_argument("--max-poses", type=int, default=10, help="most poses to report (default 10)")
    parser.set_defaults(handler=run_pose)


def argparse_bool():
    import argparse

    return argparse.BooleanOptionalAction


def _write_picture(path: Path, points: np.ndarray, model, detections) -> None:
    """Top view: the scan's height in gray, each found part's samples drawn in colour over it."""
    from binseg.pictures import write_png

    valid = np.isfinite(points).all(axis=1)
    xy = points[valid, :2]
    low, pixel = xy.min(axis=0), max(float((xy.max(axis=0) - xy.min(axis=0)).max()) / 600, 1e-4)
    shape = tuple((np.ceil((xy.max(axis=0) - low) / pixel) + 1).astype(int))[::-1]
    image = np.zeros(shape + (3,), np.uint8)
    z = points[valid, 2]
    gray = (255 * (z - z.min()) / max(float(np.ptp(z)), 1e-9)).astype(np.uint8)
    cells = ((xy - low) / pixel).astype(int)
    image[cells[:, 1], cells[:, 0]] = gray[:, None]
    colours = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212]], np.uint8)
    for index, detection in enumerate(detections):
        pose = detection.T_world_from_part
        posed = model.points @ pose[:3, :3].T + pose[:3, 3]
        cell = ((posed[:, :2] - low) / pixel).astype(int)
        inside = (cell >= 0).all(axis=1) & (cell[:, 0] < shape[1]) & (cell[:, 1] < shape[0])
        image[cell[inside, 1], cell[inside, 0]] = colours[index % len(colours)]
    write_png(path, image[::-1])


def run_pose(args) -> int:
    from binseg._checks import InputError
    from binseg.io.atomic import atomic_write_json
    from binseg.io.clouds import read_cloud, write_ply
    from binseg.pose import PoseEstimator, load_part_model

    if args.max_poses < 1:
        raise InputError(f"--max-poses must be a positive integer, got {args.max_poses}")
    start = time.perf_counter()
    model = load_part_model(args.workpiece, units=args.units)
    cloud = read_cloud(args.scan, units=args.scan_units)
    timings = {"load_ms": (time.perf_counter() - start) * 1e3}
    mask = None
    if args.segment:
        from binseg.segment import Segmenter

        segmentation = Segmenter.load(args.model).segment(cloud.points)
        mask = segmentation.labels.reshape(-1) == 1
        timings["segment_ms"] = segmentation.timings_ms["segment_total"]
    result = PoseEstimator(model).detect(cloud.points, workpiece_mask=mask, max_poses=args.max_poses)
    timings.update({f"{key}_ms": value for key, value in result.timings_ms.items()})
    args.out.mkdir(parents=True, exist_ok=True)
    for index, detection in enumerate(result.detections):
        pose = detection.T_world_from_part
        write_ply(args.out / f"part_{index:02d}.ply", (model.points @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32))
    _write_picture(args.out / "poses.png", cloud.points, model, result.detections)
    atomic_write_json(args.out / "poses.json", {
        "scan": str(args.scan), "workpiece": str(args.workpiece), "units": args.units, "segment": bool(args.segment),
        "frame": "T_world_from_part maps the CAD file's frame (metres) into the scan's frame",
        "poses": [detection.to_json() for detection in result.detections], "timings": timings})
    log.info("%d poses of %s in %s (%.0f ms) -> %s", len(result.detections), model.name, args.scan,
             sum(v for k, v in timings.items() if k in ("segment_ms", "total_ms")), args.out)
    return 0
