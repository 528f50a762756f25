"""What a model calls a raised block on a flat floor, by the block's side and height: a probe of what it learned
about size and height, away from any bin wall.

    .venv/bin/python benchmarks/block_probe.py [--model M ...] [--pixel-size 3] [--margin X]

Each frame is the model's frame size of flat floor (heights above the floor 0, 0.5 mm sensor-like noise) with
one square block in the middle; the block's top is flat. Prints, per model, a markdown table of the share
of the block's top (3 pixels in from its edge) called workpiece at the model's decision margin (or --margin);
the floor around it is reported when any of it is called workpiece. A model that sees heights above the
floor should call every block workpiece: a bin's interior holds nothing else that is raised and flat.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SIDES_PX = (20, 40, 80, 120, 180)
HEIGHTS_CM = (0.3, 1.0, 3.0, 6.0, 12.0, 20.0)


def block_shares(loaded, *, pixel_size: float, margin: float, seed: int = 0) -> tuple[np.ndarray, float]:
    """((sides, heights) share of each block top called workpiece, the largest share of floor called so)."""
    import torch

    from binseg.framing import HEIGHT_UNIT_M, frame_channels

    if loaded.preprocess.height_input not in ("floor", "support"):
        raise SystemExit(f"{loaded.path}: the probe needs a model of metric heights (floor or support input), "
                         f"not {loaded.preprocess.height_input!r}")
    size = loaded.preprocess.frame_size
    rng = np.random.default_rng(seed)
    shares = np.zeros((len(SIDES_PX), len(HEIGHTS_CM)))
    worst_floor = 0.0
    model = loaded.model.eval()
    for i, side in enumerate(SIDES_PX):
        for j, height in enumerate(HEIGHTS_CM):
            heights = rng.normal(0, 0.0005, (size, size)).astype(np.float32)
            start = (size - side) // 2
            heights[start:start + side, start:start + side] += height / 100
            encoded = heights / np.float32(HEIGHT_UNIT_M)
            channels = frame_channels(encoded, np.ones((size, size), bool), loaded.preprocess.input_channels,
                                      metres_per_unit=HEIGHT_UNIT_M, pixel_size=pixel_size)
            with torch.no_grad():
                logits = model(torch.from_numpy(np.ascontiguousarray(channels))[None])[0].numpy()
            workpiece = (logits[1] - logits[0]) > margin
            shares[i, j] = workpiece[start + 3:start + side - 3, start + 3:start + side - 3].mean()
            floor = np.ones((size, size), bool)
            floor[max(start - 3, 0):start + side + 3, max(start - 3, 0):start + side + 3] = False
            worst_floor = max(worst_floor, float(workpiece[floor].mean()))
    return shares, worst_floor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, nargs="+", default=[None], help="checkpoints (default: shipped)")
    parser.add_argument("--pixel-size", type=float, default=3.0, help="millimetres per pixel (default 3)")
    parser.add_argument("--margin", type=float, default=None, help="decision margin (default: each model's)")
    args = parser.parse_args()
    from binseg.network.checkpoint import load_checkpoint
    from binseg.segment import DEFAULT_MODEL

    for path in args.model:
        loaded = load_checkpoint(Path(path) if path is not None else DEFAULT_MODEL)
        margin = args.margin if args.margin is not None else float(loaded.meta.get("decision_margin", 0.0))
        shares, floor = block_shares(loaded, pixel_size=args.pixel_size / 1000, margin=margin)
        print(f"\n{loaded.path} (margin {margin:g}, {args.pixel_size:g} mm pixels): share of the block top called "
              f"workpiece; floor called workpiece at most {floor:.1%}\n")
        print("| block side | " + " | ".join(f"{h:g} cm high" for h in HEIGHTS_CM) + " |")
        print("| --- |" + " ---: |" * len(HEIGHTS_CM))
        for side, row in zip(SIDES_PX, shares):
            print(f"| {side} px ({side * args.pixel_size / 10:.0f} cm) | " + " | ".join(f"{v:.0%}" for v in row) + " |")


if __name__ == "__main__":
    main()
