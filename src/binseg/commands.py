"""Core subcommands: `project` (stages 1-4 on a file) and `demo`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from binseg._checks import InputError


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
    group.add_argument("--pixel-size-rule", choices=("paper", "auto", "fixed"), default=None,
                       help="paper: r or 2r when both sides exceed the frame; auto: smallest listed size >= r "
                            "that fits; fixed: r, crop the rest (default paper)")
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
    if getattr(args, "pixel_size_rule", None) is not None:
        changes["pixel_size_rule"] = args.pixel_size_rule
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


CLOUD_GLOB_SUFFIXES = (".ply", ".pcd", ".npy", ".npz", ".xyz", ".pts", ".csv", ".txt", ".png")


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files, folders (their cloud files, sorted) and globs -> a list of files; each must exist."""
    import glob

    files: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in CLOUD_GLOB_SUFFIXES and p.is_file())
            if not found:
                raise InputError(f"input folder {path} holds no point-cloud file ({', '.join(CLOUD_GLOB_SUFFIXES)})")
            files += found
        elif any(char in item for char in "*?["):
            matches = sorted(Path(p) for p in glob.glob(item))
            if not matches:
                raise InputError(f"input pattern {item!r} matches no file")
            files += matches
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f"input cloud not found: {path}")
    return files


def segmentation_outputs(points: np.ndarray, result, *, input_name: str, model_info: dict,
                         timings_ms: dict) -> dict[str, bytes | dict | np.ndarray]:
    """Everything one scan writes, in memory, so nothing is written before all of it is ready."""
    from binseg.io.clouds import ply_bytes
    from binseg.pictures import encode_png, for_display, overlay_labels
    from binseg.pipeline import split_cloud

    flat_labels = result.labels.reshape(-1)
    workpiece, background = split_cloud(points.reshape(-1, 3), flat_labels)
    grid = result.prepared.depth_map.grid
    report = {
        "input": input_name,
        "model": {k: model_info[k] for k in ("path", "arch") if k in model_info},
        "counts": {"points": int(flat_labels.size), "missing_points": result.num_missing,
                   "workpiece_points": int(len(workpiece)), "background_points": int(len(background)),
                   "workpiece_cells": int(result.cell_mask.sum())},
        "labels_shape": list(result.labels.shape),
        "grid": grid.to_json(),
        "framing": result.prepared.framing.to_json(),
        "empty_fraction": result.prepared.summary()["empty_fraction"],
        "timings_ms": timings_ms,
    }
    return {
        "workpiece.ply": ply_bytes(workpiece),
        "background.ply": ply_bytes(background),
        "labels.npy": result.labels.astype(np.uint8),
        "mask.png": encode_png(result.cell_mask.astype(np.uint8)[::-1] * 255),
        "overlay.png": encode_png(for_display(overlay_labels(result.prepared.filled, result.cell_mask))),
        "report.json": report,
    }


def write_outputs(out: Path, outputs: dict) -> None:
    from binseg.io.atomic import atomic_write_bytes, atomic_write_json, atomic_write_npy

    for name, value in outputs.items():
        if isinstance(value, dict):
            atomic_write_json(out / name, value)
        elif isinstance(value, np.ndarray):
            atomic_write_npy(out / name, value)
        else:
            atomic_write_bytes(out / name, value)


def segment_file(segmenter, path: Path, out: Path, args) -> dict:
    start = time.perf_counter()
    cloud = load_input_cloud(path, args)
    load_ms = (time.perf_counter() - start) * 1e3
    points = cloud.points.reshape(cloud.organized_shape + (3,)) if cloud.organized_shape else cloud.points
    result = segmenter.segment(points)
    timings = {"load": load_ms, **{k: v for k, v in result.timings_ms.items() if k != "segment_total"}}
    write_start = time.perf_counter()
    outputs = segmentation_outputs(points, result, input_name=str(path), model_info=segmenter.info,
                                   timings_ms=timings)
    report = outputs["report.json"]
    write_outputs(out, {k: v for k, v in outputs.items() if k != "report.json"})
    timings["write"] = (time.perf_counter() - write_start) * 1e3
    timings["total"] = (time.perf_counter() - start) * 1e3
    report["timings_ms"] = {k: round(v, 2) for k, v in timings.items()}
    write_outputs(out, {"report.json": report})
    return report


def _run_segment(args) -> int:
    from binseg.segment import Segmenter

    files = expand_inputs(args.inputs)
    segmenter = Segmenter.load(args.model, backend=args.backend,
                               pixel_size_rule="auto" if args.pixel_size_auto else None)
    names = [f.stem for f in files]
    use_subfolders = len(files) > 1
    if use_subfolders and len(set(names)) != len(names):
        names = [f"{i:04d}_{f.stem}" for i, f in enumerate(files)]
    from tqdm import tqdm

    for path, name in tqdm(list(zip(files, names)), desc="segment", unit="scan", disable=len(files) < 3):
        out = args.out / name if use_subfolders else args.out
        report = segment_file(segmenter, path, out, args)
        counts, timings = report["counts"], report["timings_ms"]
        print(f"{path}: {counts['workpiece_points']} workpiece / {counts['background_points']} background points "
              f"({counts['missing_points']} missing) in {timings['total']:.0f} ms "
              f"(network {timings['network']:.0f} ms) -> {out}")
    return 0


def _run_demo(args) -> int:
    from binseg.demo import run_demo

    return run_demo(out=args.out, seed=args.seed, model=args.model, backend=args.backend)


def register(subparsers) -> None:
    parser = subparsers.add_parser("project", help="cloud -> depth map, filled, framed and standardized",
                                   description="Project a point cloud (PLY, PCD, NPY/NPZ, XYZ/CSV, depth image) "
                                               "to an orthographic depth map, fill holes, frame and standardize.")
    parser.add_argument("input", type=Path, help="point-cloud file or depth image")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    add_input_arguments(parser)
    add_preprocess_arguments(parser)
    parser.set_defaults(handler=_run_project)

    segment = subparsers.add_parser(
        "segment", help="label every point of a scan workpiece or background",
        description="Segment scans with a trained model (default: the shipped model). Writes per scan "
                    "workpiece.ply, background.ply, labels.npy (uint8 per input point, input order), mask.png, "
                    "overlay.png and report.json (counts, per-stage times in ms).")
    segment.add_argument("inputs", nargs="+", help="cloud files, folders or glob patterns")
    segment.add_argument("--out", type=Path, required=True, help="output folder (one subfolder per scan if several)")
    segment.add_argument("--model", type=Path, default=None, help="binseg checkpoint .pt or exported .onnx "
                                                                  "(default: the shipped model)")
    segment.add_argument("--backend", choices=("torch", "onnx"), default="torch",
                         help="inference engine (onnx = onnxruntime on the CPU)")
    segment.add_argument("--pixel-size-auto", action="store_true",
                         help="let a bin larger than the model's frame use a coarser listed pixel size")
    add_input_arguments(segment)
    segment.set_defaults(handler=_run_segment)

    demo = subparsers.add_parser("demo", help="simulate a fresh bin, segment it, print IoU and timings")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    demo.add_argument("--seed", type=int, default=None, help="scene seed (default: a fresh one)")
    demo.add_argument("--model", type=Path, default=None, help="model (default: the shipped model)")
    demo.add_argument("--backend", choices=("torch", "onnx"), default="torch")
    demo.set_defaults(handler=_run_demo)
