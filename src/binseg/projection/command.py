"""`binseg project CLOUD --out DIR`: stages 1-4 on a file (depth map, filled, framed, standardized)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from binseg.cli_args import add_input_arguments, add_preprocess_arguments, load_input_cloud, preprocess_config_from_args
from binseg.io.layout import PROJECT_FILES

#: depth.png resolution: 0.1 mm per count, 6.5 m of height range in uint16.
DEPTH_PNG_SCALE_M = 0.0001


def write_projection_outputs(out: Path, prepared, *, extra: dict | None = None) -> dict:
    """depth.png (uint16 heights), preview.png, frame.npy and projection.json; each written atomically."""
    from binseg.io.atomic import atomic_write_json, atomic_write_npy
    from binseg.pictures import depth_to_rgb, side_by_side, write_png

    filled = prepared.filled
    z_min = float(filled.min())
    counts = np.clip(np.round((filled - z_min) / DEPTH_PNG_SCALE_M) + 1, 1, 65535).astype(np.uint16)
    summary = prepared.summary()
    summary["depth_png"] = {"file": PROJECT_FILES["depth"], "height_m": "z_offset_m + (count - 1) * depth_scale_m",
                            "depth_scale_m": DEPTH_PNG_SCALE_M, "z_offset_m": z_min, "empty_count": 0,
                            "orientation": "row 0 = lowest y (image drawn with +y down)"}
    summary["preview_png"] = "raw projection (holes black) | filled, +y up"
    summary["timings_ms"] = {k: round(v, 3) for k, v in prepared.timings_ms.items()}
    if extra:
        summary.update(extra)
    low, high = np.percentile(filled, [1, 99])
    preview = side_by_side([depth_to_rgb(prepared.depth_map.depth, low=low, high=high),
                            depth_to_rgb(filled, low=low, high=high)])
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / PROJECT_FILES["depth"], counts)
    write_png(out / PROJECT_FILES["preview"], preview)
    atomic_write_npy(out / PROJECT_FILES["frame"], prepared.network_input)
    if prepared.network_channels is not None and len(prepared.network_channels) > 1:
        atomic_write_npy(out / PROJECT_FILES["slope"], prepared.network_channels[1])
    atomic_write_json(out / PROJECT_FILES["summary"], summary)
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
          f"{summary['empty_fraction']:.1%} empty cells filled; frame {'x'.join(map(str, prepared.framing.frame_shape))} -> {args.out}")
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
