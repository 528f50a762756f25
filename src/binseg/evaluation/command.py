"""`binseg evaluate --model M --data DIR [DIR ...] --out REPORT` (evaluation.report) and `binseg calibrate`
(evaluation.calibrate): thin handlers."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

from binseg._checks import InputError, check_frame_size
from binseg.segment import (BACKENDS, add_decision_arguments, add_grow_frame_argument, add_localize_arguments,
                            grow_frame_from_args)


def _run_evaluate(args) -> int:
    from binseg.evaluation.report import evaluate_model, write_report
    from binseg.segment import Segmenter

    segmenter = Segmenter.load(args.model, backend=args.backend, num_threads=args.num_threads, cell=args.cell,
                               localize=args.localize, decision_margin=args.decision_margin,
                               refine_edges=args.refine_edges, grow_frame=grow_frame_from_args(args),
                               height_prior=args.height_prior, align_grid=args.align_grid)
    report, worst = evaluate_model(segmenter, args.data, num_worst=args.worst, progress=not args.no_progress)
    json_path, md_path = write_report(args.out, report, worst)
    print(f"{report['num_scans']} scans: mean IoU {100 * report['mean_iou']:.2f} % (pixels), "
          f"{100 * report['point_mean_iou']:.2f} % (points), {report['ms_per_scan']:.1f} ms per scan -> "
          f"{json_path}, {md_path}")
    return 0


def _run_calibrate(args) -> int:
    from binseg.evaluation.calibrate import (MARGINS, PRIOR_BIASES, PRIOR_MIN_HEIGHTS, PRIOR_NOISE_SIGMAS,
                                             calibrate_height_prior, calibrate_margin, validation_sources,
                                             write_calibrated)
    from binseg.height_prior import HeightPrior
    from binseg.network.checkpoint import load_checkpoint
    from binseg.segment import Segmenter
    from binseg.training.dataset import list_scan_sources

    if args.model.suffix.lower() == ".onnx":
        raise InputError(f"model {args.model} is an ONNX file; calibrate the .pt checkpoint, then `binseg export` it")
    loaded = load_checkpoint(args.model)
    if args.frame_size is not None:
        # The network is fully convolutional (trained on crops): the frame it runs on at inference is a choice of
        # the deployment, made here so the margin is measured at it and both travel in the checkpoint.
        loaded = dataclasses.replace(loaded, preprocess=dataclasses.replace(
            loaded.preprocess, frame_size=check_frame_size(args.frame_size)))
    grow_frame = grow_frame_from_args(args)
    if grow_frame is not None:
        # Like --frame-size: measured here, and carried in the checkpoint from now on.
        loaded = dataclasses.replace(loaded, preprocess=dataclasses.replace(
            loaded.preprocess, max_pixel_size=grow_frame[0], max_frame_size=grow_frame[1]))
    biases = None if args.height_priors is None else tuple(args.height_priors) or PRIOR_BIASES
    min_heights = (PRIOR_MIN_HEIGHTS if args.prior_min_heights is None
                   else tuple(h / 1000 for h in args.prior_min_heights))
    sigmas = PRIOR_NOISE_SIGMAS if args.prior_sigmas is None else tuple(args.prior_sigmas)
    if biases is not None:  # every candidate checked (HeightPrior refuses a bad one) before anything runs
        for bias, min_height, sigma in itertools.product(biases, min_heights, sigmas):
            HeightPrior(bias, min_height, sigma)
    sources = list_scan_sources(args.data) if args.all_scans else validation_sources(loaded, args.data)
    segmenter = Segmenter.from_loaded(loaded, num_threads=args.num_threads, cell=args.cell, localize=args.localize,
                                      decision_margin=0.0, height_prior=0.0)
    margins = MARGINS if args.margins is None else tuple(sorted(set(args.margins)))
    calibration = calibrate_margin(segmenter, sources, margins=margins, progress=not args.no_progress)
    _print_table("margin", calibration.table, calibration.margin)
    prior = None
    if biases is not None:
        # Measured at the chosen margin, which was measured with the prior off.
        segmenter.decision_margin = calibration.margin
        prior = calibrate_height_prior(segmenter, sources, biases, min_heights=min_heights, noise_sigmas=sigmas,
                                       progress=not args.no_progress)
        _print_table("height prior (bias, min height mm, noise sigmas)",
                     [(_prior_name(p), miou, wp) for p, miou, wp in prior.table], _prior_name(prior.prior))
    path = write_calibrated(loaded, calibration, args.out, prior)
    chosen = "off" if prior is None else (f"{prior.bias:g} above {1000 * prior.prior.min_height:g} mm / "
                                          f"{prior.prior.noise_sigmas:g} sigma")
    print(f"{calibration.num_scans} scans: decision margin {calibration.margin:g}, height prior {chosen} -> {path}")
    return 0


def _prior_name(prior) -> str:
    return f"{prior.bias:g}, {1000 * prior.min_height:g}, {prior.noise_sigmas:g}"


def _print_table(name: str, table, chosen) -> None:
    print(f"| {name} | point mean IoU | workpiece IoU |\n| ---: | ---: | ---: |")
    for value, miou, workpiece in table:
        mark = " **chosen**" if value == chosen else ""
        shown = value if isinstance(value, str) else f"{value:g}"
        print(f"| {shown} | {100 * miou:.2f} % | {100 * workpiece:.2f} %{mark} |")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="segmentation metrics of a checkpoint on labelled datasets",
        description="Run a model over labelled datasets (binseg layout or a PhoXi folder) the way `binseg segment` "
                    "does; write REPORT.json (pixel_accuracy, mean_pixel_accuracy, iou, mean_iou, "
                    "point_mean_iou, ms_per_scan, per scan), REPORT.md and REPORT_worst/*.png overlays.")
    parser.add_argument("--model", type=Path, required=True,
                        help="checkpoint written by `binseg train` (best.pt), or an exported .onnx with --backend onnx")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="inference engine, as for `binseg segment` (onnx = onnxruntime on the CPU)")
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folders with labels")
    parser.add_argument("--out", type=Path, required=True, help="report path stem: writes OUT.json, OUT.md, OUT_worst/")
    parser.add_argument("--worst", type=int, default=4, help="overlay pictures of this many worst scans (default 4)")
    parser.add_argument("--num-threads", type=int, default=None,
                        help="CPU threads of the network (default: half the available cores, at least one)")
    parser.add_argument("--cell", type=Path, default=None,
                        help="cell.json from `binseg cell`: points outside its interior are background, as in segment")
    add_localize_arguments(parser)
    add_decision_arguments(parser)
    add_grow_frame_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_run_evaluate)

    parser = subparsers.add_parser(
        "calibrate", help="measure a model's decision margin on its validation scans",
        description="Run a checkpoint over the validation scans of the run that trained it (found again in --data, "
                    "the datasets given to `binseg train`, in the same order) and choose the decision margin, the "
                    "number of logits by which workpiece must beat background, that maximizes the mean IoU of the "
                    "labelled points. Writes the checkpoint with it to --out; segment, evaluate and the Python "
                    "API use it by default (see docs/MODEL.md).")
    parser.add_argument("--model", type=Path, required=True, help="checkpoint written by `binseg train` (best.pt)")
    parser.add_argument("--data", type=Path, nargs="+", required=True,
                        help="the datasets the model was trained on (its validation scans are found among them)")
    parser.add_argument("--all-scans", action="store_true",
                        help="calibrate on every scan of --data instead (held-out scans the model never trained on)")
    parser.add_argument("--out", type=Path, required=True, help="calibrated checkpoint to write (may be --model)")
    parser.add_argument("--frame-size", type=int, default=None, metavar="PIXELS",
                        help="run the network on frames of this side (a multiple of 32) from now on, and calibrate at "
                             "it: the pixel size rule then fits the bin to this frame (default: the checkpoint's)")
    parser.add_argument("--margins", type=float, nargs="+", default=None, metavar="LOGITS",
                        help="candidate margins (default -1 to 4 in steps of 0.25); one value keeps that margin and "
                             "reports its scores, e.g. when only the frame changes")
    parser.add_argument("--height-priors", type=float, nargs="*", default=None, metavar="LOGITS",
                        help="then measure the height prior's bias (binseg.height_prior) at the chosen margin among "
                             "these candidates (no value: 0, 0.5, 1, 1.5, 2, 3, 4, 6, 100; default: the prior is off)")
    parser.add_argument("--prior-min-heights", type=float, nargs="+", default=None, metavar="MM",
                        help="with --height-priors: candidate heights above the floor, mm (default 2 3 5)")
    parser.add_argument("--prior-sigmas", type=float, nargs="+", default=None, metavar="SIGMAS",
                        help="with --height-priors: candidate multiples of the scan's noise (default 2 3 4)")
    add_grow_frame_argument(parser)
    parser.add_argument("--num-threads", type=int, default=None, help="CPU threads of the network")
    parser.add_argument("--cell", type=Path, default=None, help="cell.json from `binseg cell`, as in segment")
    add_localize_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_run_calibrate)
