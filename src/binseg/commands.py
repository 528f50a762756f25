"""Core subcommands: `project` (stages 1-4 on a file) and `demo`."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from binseg._checks import InputError

_PREPROCESS_HELP = "see `binseg project --help`"


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """Options every command that reads a scan shares (project, segment, ...)."""
    group = parser.add_argument_group("input")
    group.add_argument("--intrinsics", type=Path, help="pinhole intrinsics JSON (fx, fy, cx, cy) for depth images")
    group.add_argument("--extrinsics", type=Path, help="camera-to-world 4x4 transform (JSON, NPY or text), metres")
    group.add_argument("--units", choices=("m", "cm", "mm", "inch"), default="m", help="units of the file (default m)")
    group.add_argument("--frame", choices=("auto", "world", "camera"), default="auto",
                       help="world: z already up; camera: camera-frame cloud looking down (distance becomes "
                            "height); auto: camera for depth images without extrinsics (default)")
    group.add_argument("--depth-scale", type=float, default=0.001, help="metres per count of a 16-bit depth PNG")


def add_preprocess_arguments(parser: argparse.ArgumentParser) -> None:
    from binseg.config import PreprocessConfig

    defaults = PreprocessConfig()
    group = parser.add_argument_group("preprocessing")
    group.add_argument("--pixel-size", default=None, metavar="MM|auto",
                       help=f"resolution factor r in millimetres (default {defaults.pixel_size * 1000:g}, with the "
                            "paper's 2r rule), or 'auto' for the smallest listed size that fits the frame")
    group.add_argument("--frame-size", type=int, default=None, help=f"network frame side, multiple of 32 (default {defaults.frame_size})")
    group.add_argument("--fill-kernel", type=int, default=None, help=f"k of blur-k hole filling (default {defaults.fill_kernel})")
    group.add_argument("--roi", type=float, nargs=4, metavar=("XMIN", "XMAX", "YMIN", "YMAX"), default=None,
                       help="project only this XY box (metres) instead of the bounding box of the cloud")


def preprocess_config_from_args(args, base=None):
    from dataclasses import replace

    from binseg.config import PreprocessConfig

    config = base or PreprocessConfig()
    changes = {}
    if args.pixel_size is not None:
        if str(args.pixel_size).lower() == "auto":
            changes["pixel_size_rule"] = "auto"
        else:
            try:
                changes["pixel_size"] = float(args.pixel_size) / 1000
            except ValueError:
                raise InputError(f"--pixel-size must be millimetres or 'auto', got {args.pixel_size!r}")
    if args.frame_size is not None:
        changes["frame_size"] = args.frame_size
    if args.fill_kernel is not None:
        changes["fill_kernel"] = args.fill_kernel
    if args.roi is not None:
        changes["roi"] = tuple(args.roi)
    return replace(config, **changes) if changes else config


def load_input_cloud(path: Path, args):
    from binseg.io.clouds import read_cloud

    return read_cloud(path, intrinsics=args.intrinsics, extrinsics=args.extrinsics, units=args.units,
                      frame=args.frame, depth_scale=args.depth_scale)


def write_projection_outputs(out: Path, prepared, *, extra: dict | None = None) -> dict:
    """depth.png (uint16 heights), preview.png, frame.npy and projection.json; each written atomically."""
    from binseg.io.atomic import atomic_write_json, atomic_write_npy
    from binseg.pictures import depth_to_rgb, side_by_side, write_png

    filled = prepared.filled
    z_min = float(filled.min())
    depth_scale = 0.0001  # 0.1 mm per count: 6.5 m of height range in uint16
    counts = np.clip(np.round((filled - z_min) / depth_scale) + 1, 1, 65535).astype(np.uint16)
    summary = prepared.summary()
    summary["depth_png"] = {"file": "depth.png", "height_m": "z_offset_m + (count - 1) * depth_scale_m",
                            "depth_scale_m": depth_scale, "z_offset_m": z_min, "empty_count": 0,
                            "orientation": "row 0 = lowest y (image drawn with +y down)"}
    summary["preview_png"] = "raw projection (holes black) | filled, +y up"
    summary["timings_ms"] = {k: round(v, 3) for k, v in prepared.timings_ms.items()}
    if extra:
        summary.update(extra)
    low, high = np.percentile(filled, [1, 99])
    preview = side_by_side([depth_to_rgb(prepared.depth_map.depth, low=low, high=high),
                            depth_to_rgb(filled, low=low, high=high)])
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "depth.png", counts)
    write_png(out / "preview.png", preview)
    atomic_write_npy(out / "frame.npy", prepared.network_input)
    atomic_write_json(out / "projection.json", summary)
    return summary


def _run_project(args) -> int:
    from binseg.pipeline import preprocess

    config = preprocess_config_from_args(args)
    start = time.perf_counter()
    cloud = load_input_cloud(args.input, args)
    load_ms = (time.perf_counter() - start) * 1e3
    prepared = preprocess(cloud, config)
    summary = write_projection_outputs(args.out, prepared, extra={
        "input": str(args.input), "preprocess": config.to_json(), "load_ms": round(load_ms, 3)})
    grid = prepared.depth_map.grid
    print(f"projected {summary['num_points_projected']} of {summary['num_points']} points onto "
          f"{grid.shape[0]}x{grid.shape[1]} cells at {grid.pixel_size * 1000:g} mm; "
          f"{summary['empty_fraction']:.1%} empty cells filled; frame {prepared.framing.frame_size} -> {args.out}")
    return 0


def _run_demo(args) -> int:
    from binseg.pipeline import preprocess, frame_mask_to_labels
    from binseg.config import PreprocessConfig
    from binseg.synthetic import make_toy_scene
    from binseg.pictures import overlay_labels, write_png

    cloud = make_toy_scene(seed=args.seed)
    prepared = preprocess(cloud, PreprocessConfig(frame_size=512))
    write_projection_outputs(args.out, prepared, extra={"input": "built-in toy scene", "seed": args.seed})
    # No network yet: round-trip the ground-truth labels through the frame to show stage 5.
    labels = frame_mask_to_labels(prepared.frame_labels == 1, prepared)
    agree = float((labels == cloud.labels).mean())
    write_png(args.out / "labels.png", overlay_labels(prepared.filled, prepared.cell_labels))
    print(f"toy scene: {cloud.num_points} points, {prepared.summary()['empty_fraction']:.1%} empty cells, "
          f"labels back on points agree with ground truth for {agree:.2%}; pictures in {args.out}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("project", help="cloud -> depth map, filled, framed and standardized",
                                   description="Project a point cloud (PLY, PCD, NPY/NPZ, XYZ/CSV, depth image) "
                                               "to an orthographic depth map, fill holes, frame and standardize.")
    parser.add_argument("input", type=Path, help="point-cloud file or depth image")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    add_input_arguments(parser)
    add_preprocess_arguments(parser)
    parser.set_defaults(handler=_run_project)

    demo = subparsers.add_parser("demo", help="run the pipeline on a built-in scene and write pictures")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(handler=_run_demo)
