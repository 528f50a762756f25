"""`binseg cell --empty EMPTY... --out cell.json`: measure the bin of a work cell from empty-bin scans.
`binseg level SCAN... --out T_world_from_cam.json`: the camera's up direction from its own scans, once for a cell."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _run_cell(args) -> int:
    from binseg._checks import InputError
    from binseg.cli_args import expand_inputs, load_input_cloud
    from binseg.localization.bin import detect_bin
    from binseg.localization.cell import Cell, write_cell
    from binseg.localization.overlay import detection_picture
    from binseg.pictures import write_png
    from binseg.types import finite_rows

    files = expand_inputs(args.empty)
    clouds = [load_input_cloud(path, args).points for path in files]
    points = np.concatenate([cloud[finite_rows(cloud)] for cloud in clouds])
    if len(points) == 0:
        raise InputError(f"the empty-bin scans {', '.join(map(str, files))} hold no measured point")
    detection = detect_bin(points, roi_margin=args.margin)
    cell = Cell.from_detection(detection, sources=[str(f) for f in files], num_points=len(points))
    write_cell(args.out, cell)
    if args.overlay is not None:
        write_png(args.overlay, detection_picture(points, detection))
    polygon = detection.inner_polygon_xy
    size = polygon.max(axis=0) - polygon.min(axis=0)
    what = (f"bin interior {size[0]:.3f} x {size[1]:.3f} m, rim {detection.rim_z - detection.floor_z:.3f} m above "
            f"the floor" if detection.is_bin else f"no bin: flat work surface {size[0]:.3f} x {size[1]:.3f} m")
    print(f"{args.out}: {what} (floor tilted {detection.diagnostics['floor_tilt_deg']:.2f} deg, confidence "
          f"{detection.confidence:.2f}); roi {' '.join(f'{v:.3f}' for v in detection.roi)} from {len(files)} scan(s)")
    return 0


def _run_level(args) -> int:
    from binseg._checks import InputError
    from binseg.cli_args import expand_inputs
    from binseg.io.atomic import atomic_write_json
    from binseg.io.camera import level_transform
    from binseg.io.clouds import T_UP_FROM_CAM, read_cloud
    from binseg.types import finite_rows

    files = expand_inputs(args.scans)
    # Flipped z up only (--frame camera); levelled once on all of them together.
    clouds = [read_cloud(path, intrinsics=args.intrinsics, units=args.units, frame="camera",
                         depth_scale=args.depth_scale).points for path in files]
    points = np.concatenate([cloud[finite_rows(cloud)] for cloud in clouds])
    if len(points) == 0:
        raise InputError(f"the scans {', '.join(map(str, files))} hold no measured point")
    transform = level_transform(points) @ T_UP_FROM_CAM
    atomic_write_json(args.out, {"T_world_from_cam": transform.round(12).tolist(),
                                 "source": "binseg level", "scans": [str(f) for f in files]})
    optical_axis = transform[:3, :3] @ np.array([0.0, 0.0, 1.0])
    tilt = float(np.degrees(np.arccos(np.clip(-optical_axis[2], -1.0, 1.0))))
    print(f"{args.out}: the camera looks {tilt:.2f} deg off straight down (from {len(files)} scan(s)); "
          f"give --extrinsics {args.out} to every command for this cell")
    return 0


def register(subparsers) -> None:
    from binseg.cli_args import add_input_arguments

    parser = subparsers.add_parser(
        "cell", help="measure the bin (interior, floor plane, roi) from empty-bin scans",
        description="Detect the bin in one or more empty-bin scans of a work cell (merged) and write its "
                    "interior outline, floor plane and region of interest to a cell JSON file.")
    parser.add_argument("--empty", nargs="+", required=True, metavar="EMPTY",
                        help="empty-bin scans: files, folders or glob patterns")
    parser.add_argument("--out", type=Path, required=True, help="cell file to write (JSON)")
    parser.add_argument("--overlay", type=Path, default=None, metavar="PNG",
                        help="also write a picture of the detection (height colours, interior green, floor yellow)")
    parser.add_argument("--margin", type=float, default=0.02, help="roi margin around the interior, metres (default 0.02)")
    add_input_arguments(parser)
    parser.set_defaults(handler=_run_cell)

    from binseg.io.clouds import UNITS

    parser = subparsers.add_parser(
        "level", help="the camera's up direction from its own scans (no calibration): an extrinsics file",
        description="For a camera with no extrinsics calibration: read scans in the camera's frame, find their "
                    "support (the table or floor: of the large planes facing the camera, the one with the fewest "
                    "points below it) and write the camera-to-world rotation that makes it level, as an extrinsics "
                    "JSON file. Every later command of the cell takes it with --extrinsics, so that all scans share "
                    "one frame (--frame level levels each scan on its own).")
    parser.add_argument("scans", nargs="+", help="scans in the camera's frame (files, folders or glob patterns), "
                                                 "e.g. of the empty bin")
    parser.add_argument("--out", type=Path, required=True, help="extrinsics file to write (JSON, T_world_from_cam)")
    parser.add_argument("--intrinsics", type=Path, help="pinhole intrinsics JSON (fx, fy, cx, cy) for depth images")
    parser.add_argument("--units", choices=tuple(UNITS), default="m", help="units of the files (default m)")
    parser.add_argument("--depth-scale", type=float, default=0.001, help="metres per count of a 16-bit depth PNG")
    parser.set_defaults(handler=_run_level)
