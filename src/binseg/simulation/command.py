"""`binseg simulate` (write a simulated dataset, or --list the built-ins) and `binseg preview` (contact sheet)."""

from __future__ import annotations

from pathlib import Path

from binseg._checks import InputError


def _run_simulate(args) -> int:
    from binseg.simulation.bins import list_bins
    from binseg.simulation.noise import NOISE_MODELS
    from binseg.simulation.workpieces import list_workpieces

    if args.list:
        for title, names in (("bins", list_bins()), ("workpieces", list_workpieces()),
                             ("noise models", {name: "" for name in NOISE_MODELS})):
            print(f"{title}:")
            for name, description in names.items():
                print(f"  {name:16s} {description}")
        return 0
    if args.out is None or args.scans is None:
        raise InputError("simulate needs --out DIR and --scans N (or --list)")
    from binseg.simulation.dataset import simulate_dataset

    out = simulate_dataset(args.out, num_scans=args.scans, bin=args.bin, workpiece=args.workpiece,
                           noise=args.noise, seed=args.seed, resolution=args.resolution,
                           scans_per_scene=args.scans_per_scene, num_parts=args.parts, units=args.units,
                           bin_units=args.bin_units, workers=args.workers, shard=args.shard,
                           pictures=not args.no_pictures, progress=True)
    from binseg.io.layout import list_scan_dirs

    print(f"{len(list_scan_dirs(out))} scans in {out}")
    return 0


def _run_preview(args) -> int:
    from binseg.simulation.preview import write_contact_sheet

    path, count = write_contact_sheet(args.dataset, args.out, max_scans=args.max_scans)
    print(f"contact sheet of {count} scans -> {path}")
    return 0


def register(subparsers) -> None:
    from binseg.simulation.sensor import RESOLUTION
    from binseg.simulation.scene import SCANS_PER_SCENE

    parser = subparsers.add_parser(
        "simulate", help="simulated training data: parts dropped into a bin, scanned with sensor noise",
        description="Drop workpieces into a bin with pybullet, scan at several fill levels with a ray-cast "
                    "structured-light sensor, and write a dataset folder (see docs/SIMULATION.md).")
    parser.add_argument("--list", action="store_true", help="print the built-in bins, workpieces and noise models")
    parser.add_argument("--out", type=Path, help="dataset folder (resumes when it holds the same settings)")
    parser.add_argument("--scans", type=int, help="number of scans in the dataset")
    parser.add_argument("--bin", type=str, default="euro_quarter", help="built-in bin name or mesh file (default euro_quarter)")
    parser.add_argument("--workpiece", type=str, default="plate_holes",
                        help="built-in part name, 'random', or a CAD file (default plate_holes)")
    parser.add_argument("--units", choices=("m", "cm", "mm", "inch"), default="mm", help="units of a workpiece CAD file (default mm)")
    parser.add_argument("--bin-units", choices=("m", "cm", "mm", "inch"), default="m", help="units of a bin mesh file (default m)")
    parser.add_argument("--noise", choices=("ideal", "phoxi", "structured-light"), default="phoxi",
                        help="sensor noise model (default phoxi)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--resolution", type=int, default=RESOLUTION, help=f"camera image side in pixels (default {RESOLUTION})")
    parser.add_argument("--scans-per-scene", type=int, default=SCANS_PER_SCENE,
                        help=f"scans at rising fill levels of one drop sequence (default {SCANS_PER_SCENE})")
    parser.add_argument("--parts", type=int, default=None, help="parts in the full bin (default: random up to a full bin)")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    parser.add_argument("--shard", type=str, default=None, metavar="I/N", help="write only shard I of N (0-based)")
    parser.add_argument("--no-pictures", action="store_true", help="skip depth.png and labels.png")
    parser.set_defaults(handler=_run_simulate)

    preview = subparsers.add_parser("preview", help="contact sheet of a dataset: depth and labels side by side")
    preview.add_argument("dataset", type=Path, help="dataset folder")
    preview.add_argument("--out", type=Path, required=True, help="PNG file to write")
    preview.add_argument("--max-scans", type=int, default=12, help="scans on the sheet (default 12)")
    preview.set_defaults(handler=_run_preview)
