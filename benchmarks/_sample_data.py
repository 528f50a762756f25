"""Randomized simulated scans for the benchmarks that judge a model on data, when none is given on the command
line (`make bench` runs every benchmark without arguments): a small set simulated here, once, and reused."""

from __future__ import annotations

from pathlib import Path

#: Where the set is kept: under out/, which `make clean` removes.
SAMPLE_GROUP = Path(__file__).resolve().parent.parent / "out" / "benchmark-data"


def randomized_group(*, scans: int = 8, seed: int = 4242, resolution: int = 320) -> Path:
    """A folder of binseg datasets (benchmarks' DATASET_GROUP) holding one dataset of `scans` randomized,
    uncropped scans of random parts (four a scene), simulated on first use; later calls find it complete."""
    from binseg.simulation.dataset import simulate_dataset

    print(f"no data given: simulating (or reusing) {scans} randomized scans in {SAMPLE_GROUP}", flush=True)
    simulate_dataset(SAMPLE_GROUP / "random", num_scans=scans, workpiece="random", seed=seed, resolution=resolution,
                     scans_per_scene=4, randomize=True, pictures=False, progress=False)
    return SAMPLE_GROUP


def parse_group_arguments(description: str, add_options=None):
    """The command line of a benchmark over dataset groups: GROUP ... (default: randomized_group()) and --model;
    add_options(parser) adds the benchmark's own."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("groups", type=Path, nargs="*",
                        help="folders of datasets of randomized scans (default: a small set simulated here)")
    parser.add_argument("--model", type=Path, default=None, help="checkpoint (default: shipped)")
    if add_options is not None:
        add_options(parser)
    args = parser.parse_args()
    if not args.groups:
        args.groups = [randomized_group()]
    return args
