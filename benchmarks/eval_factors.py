"""Where a model loses on randomized scenes: the point mean IoU of `binseg evaluate` reports, per scene factor.

    .venv/bin/python benchmarks/eval_factors.py REPORT.json [REPORT.json ...] [--worst 10] [--detection]

Each report's per-scan figures are joined with the factors the simulator recorded in each scan's scan.json
(sensor, bin style, robot in view, ...; `binseg simulate --randomize`) and with the pixel size the model
used, then averaged over the scans that share a value (the mean of the scans' point mean IoU). Prints a
markdown table per factor and the worst scans. --detection also runs bin detection on every scan and judges
it against the scan's recorded bin_truth as benchmarks/localization.py does (floor within 1 degree and 5 mm,
outline within 1 cm on the rim the scan sees): "detection" is ok, FAIL (a bin, judged wrong) or the kind found
instead of the bin (flat_surface).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

FACTORS = ("sensor", "bin_style", "robot", "support", "num_neighbours")


def _detection(folder: Path) -> str:
    import sys

    if str(Path(__file__).parent) not in sys.path:  # benchmarks/localization.py's judge, imported once
        sys.path.insert(0, str(Path(__file__).parent))
    from localization import judge

    from binseg.io.layout import read_scan
    from binseg.localization import detect_bin
    from binseg.simulation.truth import read_bin_truth

    scan = read_scan(folder)
    if "bin_truth" not in scan.meta:
        return "no truth"
    truth = read_bin_truth(scan.meta)
    detection = detect_bin(scan.points)
    if truth["kind"] == "bin" and not detection.is_bin:
        return detection.kind
    return "ok" if judge(detection, truth, scan.points)[0] else "FAIL"


def scan_rows(report_path: Path, *, detection: bool = False) -> list[dict]:
    report = json.loads(Path(report_path).read_text())
    folders = {Path(d).name: Path(d) for d in report["data"]}
    rows = []
    for scan in report["per_scan"]:
        dataset, name = scan["scan"].split("/", 1)
        meta_path = folders[dataset] / "scans" / name / "scan.json"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        factors = meta.get("factors", {})
        rows.append({"scan": f"{Path(report_path).stem}:{scan['scan']}", "miou": scan["point_mean_iou"],
                     "workpiece": scan["point_iou"]["workpiece"],
                     "pixel_mm": round(scan["pixel_size_m"] * 1000, 1),
                     **{factor: factors.get(factor) for factor in FACTORS},
                     **({"detection": _detection(meta_path.parent)} if detection else {})})
    return rows


def _order(value):
    """Numbers (and booleans) in numeric order, then names and None in text order."""
    numeric = isinstance(value, (int, float))
    return (not numeric, value if numeric else str(value))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reports", type=Path, nargs="+", help="REPORT.json files written by `binseg evaluate`")
    parser.add_argument("--worst", type=int, default=10, help="list this many worst scans")
    parser.add_argument("--detection", action="store_true", help="judge bin detection on each scan too")
    args = parser.parse_args()
    rows = [row for report in args.reports for row in scan_rows(report, detection=args.detection)
            if row["miou"] is not None]
    if not rows:
        raise SystemExit("the reports hold no scan with a point mean IoU")
    print(f"{len(rows)} scans from {len(args.reports)} report(s); mean of the scans' point mean IoU: "
          f"{sum(r['miou'] for r in rows) / len(rows):.2%}\n")
    for factor in ("pixel_mm", *FACTORS, *(("detection",) if args.detection else ())):
        groups = defaultdict(list)
        for row in rows:
            groups[row[factor]].append(row["miou"])
        print(f"| {factor} | scans | point mean IoU |\n| --- | ---: | ---: |")
        for value in sorted(groups, key=_order):
            print(f"| {value} | {len(groups[value])} | {sum(groups[value]) / len(groups[value]):.2%} |")
        print()
    print("| worst scans | point mean IoU | workpiece IoU | pixel mm | sensor | bin style | robot |\n"
          "| --- | ---: | ---: | ---: | --- | --- | --- |")
    for row in sorted(rows, key=lambda r: r["miou"])[:args.worst]:
        workpiece = "" if row["workpiece"] is None else f"{row['workpiece']:.2%}"
        print(f"| {row['scan']} | {row['miou']:.2%} | {workpiece} | {row['pixel_mm']:g} | {row['sensor']} | "
              f"{row['bin_style']} | {row['robot']} |")


if __name__ == "__main__":
    main()
