"""`binseg cell --empty EMPTY... --out cell.json`: measure the bin of a work cell from empty-bin scans."""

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
