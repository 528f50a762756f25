"""Forward time of each network per frame size on this machine, and the ratio of the patch-wise baseline
(pcnn, one classification per pixel) to the FCNs for one full map (the paper: 23 s vs 0.08 s on a GPU, ~290x).

    python benchmarks/models.py                       # the table in docs/NETWORKS.md
    python benchmarks/models.py --sizes 256 --archs unet fcn8s --repeats 5

Prints one markdown row per (model, frame size): median milliseconds per (1, 1, s, s) forward in
inference mode, and the parameter count. Untrained weights: speed does not depend on their values.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from binseg.network.build import create_model
from binseg.network.predict import run_model

#: (label, arch, hyper): the default real-time net, its variants, the paper's FCN-8s and the baseline.
VARIANTS = {
    "unet": [("unet-16 half-res stem (recommended)", "unet", {"base_channels": 16, "stem_stride": 2}),
             ("unet-16", "unet", {"base_channels": 16, "stem_stride": 1}),
             ("unet-8", "unet", {"base_channels": 8, "stem_stride": 1}),
             ("unet-8 half-res stem", "unet", {"base_channels": 8, "stem_stride": 2}),
             ("unet-16 separable", "unet", {"base_channels": 16, "separable": True, "stem_stride": 1})],
    "fcn8s": [("fcn8s (VGG16)", "fcn8s", {})],
    "pcnn": [("pcnn 17x17 patches", "pcnn", {})],
}


def time_forward(model: torch.nn.Module, size: int, repeats: int) -> float:
    """Median seconds of one (1, 1, size, size) forward, after one warm-up run."""
    frames = torch.randn(1, 1, size, size)
    samples = []
    with torch.inference_mode():
        run_model(model, frames)
        for _ in range(repeats):
            start = time.perf_counter()
            run_model(model, frames)
            samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 320, 512])
    parser.add_argument("--archs", nargs="+", default=["unet", "fcn8s", "pcnn"], choices=sorted(VARIANTS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ratio-size", type=int, default=256, help="frame side of the pcnn / FCN ratio")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    print("| model | frame | ms per forward | parameters |\n|---|---|---|---|")
    measured = {}
    for arch in args.archs:
        for label, name, hyper in VARIANTS[arch]:
            model = create_model(name, **hyper).eval()
            parameters = sum(p.numel() for p in model.parameters())
            for size in args.sizes:
                if name == "pcnn" and size != args.ratio_size:
                    continue  # seconds per map: one size is enough for the ratio
                repeats = 1 if name == "pcnn" or (name == "fcn8s" and size > 320) else args.repeats
                seconds = time_forward(model, size, repeats)
                measured[(label, size)] = seconds
                print(f"| {label} | {size} | {seconds * 1e3:.1f} | {parameters / 1e6:.2f} M |", flush=True)
    size = args.ratio_size
    baseline = next((v for (label, s), v in measured.items() if label.startswith("pcnn") and s == size), None)
    if baseline is not None:
        print(f"\npatch-wise baseline / FCN for one {size}x{size} map:")
        for (label, s), seconds in measured.items():
            if s == size and not label.startswith("pcnn"):
                print(f"  pcnn / {label}: {baseline / seconds:.0f}x ({baseline:.2f} s vs {seconds * 1e3:.1f} ms)")


if __name__ == "__main__":
    main()
