"""`binseg simulate` (write a simulated dataset, or --list the built-ins) and `binseg preview` (contact sheet)."""

from __future__ import annotations

from pathlib import Path

from binseg._checks import InputError


def _run_simulate(args) -> int:
    from binseg.simulation.bins import list_bins
    from binseg.simulation.noise import NOISE_MODELS
    from binseg.simulation.workpieces import list_workpieces

    from binseg.simulation.randomize import FACTORS
    from binseg.simulation.sensor import SENSORS

    if args.list:
        for title, names in (("bins", list_bins()), ("workpieces", list_workpieces()),
                             ("noise models", {name: "" for name in NOISE_MODELS}),
                             ("sensors (--sensor)", {name: spec.description for name, spec in SENSORS.items()}),
                             ("scene factors (--randomize draws them; --<factor> fixes one)",
                              {name.replace("_", "-"): f"{f.help}; random: {f.random}" for name, f in FACTORS.items()})):
            print(f"{title}:")
            for name, description in names.items():
                print(f"  {name:16s} {description}")
        return 0
    if args.out is None or args.scans is None:
        raise InputError("simulate needs --out DIR and --scans N (or --list)")
    from binseg.simulation.dataset import simulate_dataset

    factors = {name: getattr(args, f"factor_{name}") for name in FACTORS if getattr(args, f"factor_{name}") is not None}
    if args.no_bin:
        factors["scene_kind"] = "flat_surface"
    if factors and not args.randomize:
        flags = ", ".join("--" + name.replace("_", "-") for name in factors)
        raise InputError(f"{flags} fix factors of randomized scenes; add --randomize")
    out = simulate_dataset(args.out, num_scans=args.scans, bin=args.bin, workpiece=args.workpiece,
                           noise=args.noise, seed=args.seed, resolution=args.resolution,
                           scans_per_scene=args.scans_per_scene, num_parts=args.parts, units=args.units,
                           bin_units=args.bin_units, workers=args.workers, shard=args.shard,
                           pictures=not args.no_pictures, progress=True, randomize=args.randomize,
                           factors=factors, views_per_fill=args.views_per_fill, crop_to_bin=args.crop_to_bin)
    from binseg.io.layout import list_scan_dirs

    print(f"{len(list_scan_dirs(out))} scans in {out}")
    return 0


def _run_preview(args) -> int:
    from binseg.simulation.preview import write_contact_sheet

    path, count = write_contact_sheet(args.dataset, args.out, max_scans=args.max_scans)
    print(f"contact sheet of {count} scans -> {path}")
    return 0


def _yes_no(text: str) -> bool:
    import argparse

    if text.lower() in ("yes", "true", "1"):
        return True
    if text.lower() in ("no", "false", "0"):
        return False
    raise argparse.ArgumentTypeError(f"must be yes or no, got {text!r}")


def register(subparsers) -> None:
    from binseg.simulation.noise import NOISE_MODELS
    from binseg.simulation.randomize import FACTORS
    from binseg.simulation.scene import RANDOMIZED_SCANS_PER_SCENE, SCANS_PER_SCENE
    from binseg.simulation.sensor import RESOLUTION
    from binseg.types import UNITS

    parser = subparsers.add_parser(
        "simulate", help="simulated training data: parts dropped into a bin, scanned with sensor noise",
        description="Drop workpieces into a bin with pybullet, scan at several fill levels with a ray-cast "
                    "structured-light sensor, and write a dataset folder (see docs/SIMULATION.md).")
    parser.add_argument("--list", action="store_true", help="print the built-in bins, workpieces and noise models")
    parser.add_argument("--out", type=Path, help="dataset folder (resumes when it holds the same settings)")
    parser.add_argument("--scans", type=int, help="number of scans in the dataset")
    parser.add_argument("--bin", type=str, default=None,
                        help="built-in bin name or mesh file (default euro_quarter; with --randomize: procedural "
                             "bins, or a folder of mesh files to draw from)")
    parser.add_argument("--workpiece", type=str, default="plate_holes",
                        help="built-in part name, 'random', or a CAD file (default plate_holes)")
    parser.add_argument("--units", choices=tuple(UNITS), default="mm", help="units of a workpiece CAD file (default mm)")
    parser.add_argument("--bin-units", choices=(*UNITS, "auto"), default=None,
                        help="units of a bin mesh file (default m; with --randomize auto: guessed from the size)")
    parser.add_argument("--noise", choices=tuple(NOISE_MODELS), default=None,
                        help="sensor noise model (default phoxi; with --randomize each sensor's own)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--resolution", type=int, default=RESOLUTION, help=f"camera image side in pixels (default {RESOLUTION})")
    parser.add_argument("--scans-per-scene", type=int, default=None,
                        help=f"scans at rising fill levels of one drop sequence (default {SCANS_PER_SCENE}; with "
                             f"--randomize {RANDOMIZED_SCANS_PER_SCENE}, which shares each scene's physics among "
                             "more scans)")
    parser.add_argument("--parts", type=int, default=None, help="parts in the full bin (default: random up to a full bin)")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    parser.add_argument("--shard", type=str, default=None, metavar="I/N", help="write only shard I of N (0-based)")
    parser.add_argument("--no-pictures", action="store_true", help="skip depth.png and labels.png")
    parser.add_argument("--crop-to-bin", action="store_true",
                        help="record roi_xy (the bin footprint + 3 cm) so readers crop each scan to the bin "
                             "(default: the whole view, as a sensor sees it)")
    randomizing = parser.add_argument_group(
        "scene randomization", "--randomize draws every factor per scene from the seed; each option below "
                               "fixes one factor (see --list for the random ranges)")
    randomizing.add_argument("--randomize", action="store_true",
                             help="random bins, supports, neighbours, clutter, robot, sensor and camera per scene")
    randomizing.add_argument("--views-per-fill", type=int, default=1,
                             help="scans of each fill level from different cameras (default 1; physics is shared)")
    randomizing.add_argument("--no-bin", action="store_true", help="parts on the work surface without a bin "
                                                                     "(same as --scene-kind flat_surface)")
    for name, factor in FACTORS.items():
        flag = "--" + name.replace("_", "-")
        if factor.kind == "choice":
            randomizing.add_argument(flag, dest=f"factor_{name}", choices=factor.allowed, default=None, help=factor.help)
        elif factor.kind == "bool":
            randomizing.add_argument(flag, dest=f"factor_{name}", type=_yes_no, default=None, metavar="yes|no",
                                     help=factor.help)
        else:
            low, high = factor.allowed
            randomizing.add_argument(flag, dest=f"factor_{name}", type=int if factor.kind == "int" else float,
                                     default=None, help=f"{factor.help} ({low:g}..{high:g})")
    parser.set_defaults(handler=_run_simulate)

    preview = subparsers.add_parser("preview", help="contact sheet of a dataset: depth and labels side by side")
    preview.add_argument("dataset", type=Path, help="dataset folder")
    preview.add_argument("--out", type=Path, required=True, help="PNG file to write")
    preview.add_argument("--max-scans", type=int, default=12, help="scans on the sheet (default 12)")
    preview.set_defaults(handler=_run_preview)
