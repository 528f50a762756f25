"""`binseg label-editor DIR`: correct a dataset's labels in the browser."""

from __future__ import annotations

from pathlib import Path


def _run_editor(args) -> int:
    from binseg.relabel.app import run_editor

    return run_editor(args.dataset, port=args.port, open_browser=not args.no_browser)


def register(subparsers) -> None:
    from binseg.relabel.app import DEFAULT_PORT

    parser = subparsers.add_parser(
        "label-editor", help="correct labelled depth maps in the browser (served on 127.0.0.1 only)",
        description="Serve a local web page (127.0.0.1 only) that shows each scan's labelled depth map, "
                    "workpiece red and background blue, for correction with a rectangle and a brush. Saving "
                    "keeps the automatic labels, marks the scan label_source manual and relabels its points.")
    parser.add_argument("dataset", type=Path, metavar="DIR", help="a binseg dataset folder (e.g. from autolabel)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port on 127.0.0.1 (default {DEFAULT_PORT}; 0 = any free)")
    parser.add_argument("--no-browser", action="store_true", help="only print the address; do not open a browser")
    parser.set_defaults(handler=_run_editor)
