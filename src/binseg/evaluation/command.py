"""`binseg evaluate --model M --data DIR [DIR ...] --out REPORT`: thin handler over evaluation.report."""

from __future__ import annotations

from pathlib import Path


def _run_evaluate(args) -> int:
    import torch

    from binseg.evaluation.report import evaluate_model, write_report
    from binseg.network.checkpoint import load_checkpoint

    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    loaded = load_checkpoint(args.model)
    report, worst = evaluate_model(loaded, args.data, num_worst=args.worst, progress=not args.no_progress)
    json_path, md_path = write_report(args.out, report, worst)
    print(f"{report['num_scans']} scans: mean IoU {100 * report['mean_iou']:.2f} % (pixels), "
          f"{100 * report['point_mean_iou']:.2f} % (points), {report['ms_per_scan']:.1f} ms per scan -> "
          f"{json_path}, {md_path}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="segmentation metrics of a checkpoint on labelled datasets",
        description="Run a checkpoint over labelled datasets (binseg layout or a PhoXi folder) with its own "
                    "preprocessing; write REPORT.json (pixel_accuracy, mean_pixel_accuracy, iou, mean_iou, "
                    "point_mean_iou, ms_per_scan, per scan), REPORT.md and REPORT_worst/*.png overlays.")
    parser.add_argument("--model", type=Path, required=True, help="checkpoint written by `binseg train` (best.pt)")
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folders with labels")
    parser.add_argument("--out", type=Path, required=True, help="report path stem: writes OUT.json, OUT.md, OUT_worst/")
    parser.add_argument("--worst", type=int, default=4, help="overlay pictures of this many worst scans (default 4)")
    parser.add_argument("--num-threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_run_evaluate)
