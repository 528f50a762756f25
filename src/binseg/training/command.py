"""`binseg train` and `binseg export`: thin handlers over binseg.training.train and
binseg.network.export.export_onnx. Lightning and torch are imported only inside the handlers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from binseg._checks import InputError


def _hyper_value(text: str):
    """'base_channels=16' -> ('base_channels', 16): values parsed as JSON (numbers, true/false), else text."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--hyper must be NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        return name.strip(), json.loads(value)
    except json.JSONDecodeError:
        return name.strip(), value


def _devices(text: str):
    return int(text) if text.isdigit() else text


#: CLI flag -> TrainConfig field, for the options that are passed only when given (defaults live there).
_TRAIN_OPTIONS = ("arch", "epochs", "batch_size", "learning_rate", "loss", "val_fraction", "split_file", "seed",
                  "crop_size", "scale", "noise_std", "dropout", "gain", "tilt", "patch_pixels", "max_minutes", "cache_dir",
                  "pretrained_backbone", "init_from", "accelerator", "devices", "num_nodes", "strategy", "num_workers",
                  "num_threads")


def _run_train(args) -> int:
    from binseg.commands import preprocess_config_from_args
    from binseg.config import REALTIME_PREPROCESS
    from binseg.training import train

    options = {name: getattr(args, name) for name in _TRAIN_OPTIONS if getattr(args, name) is not None}
    options["hyper"] = dict(args.hyper or [])
    if args.base_channels is not None:
        options["hyper"].setdefault("channels" if args.arch == "pcnn" else "base_channels", args.base_channels)
    options["resume"] = args.resume
    options["augment"] = not args.no_augment
    options["context"] = not args.no_context
    options["progress"] = not args.no_progress
    # Training's own default frame is small (CPU real-time); the paper's 800 is one flag away.
    preprocess = preprocess_config_from_args(args, base=REALTIME_PREPROCESS)
    best = train(data=args.data, out=args.out, preprocess=preprocess, **options)
    if best is None:  # a DDP rank other than 0: rank 0 reports
        return 0
    from binseg.network.checkpoint import load_checkpoint

    loaded = load_checkpoint(best)
    print(f"best {loaded.arch} checkpoint (val loss {loaded.meta.get('best_val_loss', float('nan')):.4f}, "
          f"epoch {loaded.meta.get('epoch')}) -> {best}")
    return 0




def _run_export(args) -> int:
    from binseg.network.checkpoint import load_checkpoint
    from binseg.network.export import OnnxModel, export_onnx

    if args.onnx is None:
        raise InputError("export needs an output: --onnx OUT.onnx")
    loaded = load_checkpoint(args.model)
    path = export_onnx(loaded, args.onnx, args.frame_size)
    import numpy as np

    from binseg.network.predict import predict_logits

    size = args.frame_size or loaded.preprocess.frame_size
    check = np.random.default_rng(0).normal(size=(1, 1, size, size)).astype(np.float32)
    difference = float(np.abs(OnnxModel(path).predict_logits(check) - predict_logits(loaded.model, check)).max())
    print(f"exported {loaded.arch} ({size}x{size} frames, dynamic batch) -> {path}; "
          f"max |onnxruntime - torch| = {difference:.2e}")
    return 0


def register(subparsers) -> None:
    from binseg.commands import add_preprocess_arguments

    parser = subparsers.add_parser(
        "train", help="train a network on labelled datasets",
        description="Train a segmentation network on one or more labelled dataset folders (mixed). Training's "
                    "preprocessing defaults differ from `project`'s: 256-pixel frames, 2 mm pixels, rule auto "
                    "(the real-time setting; --frame-size 800 --pixel-size 1 --pixel-size-rule paper is the paper's). Writes "
                    "OUT/best.pt (lowest validation loss) and OUT/last.pt, self-describing checkpoints that "
                    "`segment` and `evaluate` use alone, plus logs, curves.png and Lightning checkpoints for "
                    "--resume. Defaults not shown here are the paper's (see docs/NETWORKS.md).")
    parser.add_argument("data", type=Path, nargs="+", help="dataset folders (binseg layout or a PhoXi folder)")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    model = parser.add_argument_group("model")
    model.add_argument("--arch", choices=("unet", "fcn8s", "pcnn"), default=None, help="network (default unet)")
    model.add_argument("--hyper", type=_hyper_value, action="append", metavar="NAME=VALUE",
                       help="network hyperparameter, repeatable (e.g. base_channels=16)")
    model.add_argument("--base-channels", type=int, default=None,
                       help="shortcut for --hyper base_channels=N (unet; channels for pcnn)")
    model.add_argument("--pretrained-backbone", type=Path, default=None, metavar="FILE",
                       help="fcn8s: torchvision vgg16 ImageNet weights (.pth) to start from; never downloaded")
    model.add_argument("--init-from", type=Path, default=None, metavar="MODEL.pt",
                       help="start from this binseg checkpoint's weights (fine-tune, e.g. the shipped model on "
                            "your cell's scans); same arch and hyperparameters")
    optimisation = parser.add_argument_group("optimisation (defaults: the paper's)")
    optimisation.add_argument("--epochs", type=int, default=None, help="maximum epochs (default 350)")
    optimisation.add_argument("--max-minutes", type=float, default=None, help="stop after this wall time")
    optimisation.add_argument("--batch-size", type=int, default=None, help="frames per batch (default 12)")
    optimisation.add_argument("--learning-rate", "--lr", type=float, default=None, help="Adam step size (default 1e-5)")
    optimisation.add_argument("--loss", choices=("class_mean", "pixel"), default=None,
                              help="cross-entropy averaged per class then over classes (default, paper) or per pixel")
    optimisation.add_argument("--seed", type=int, default=None)
    data = parser.add_argument_group("data")
    data.add_argument("--val-fraction", type=float, default=None, help="seeded random validation share (default 0.1)")
    data.add_argument("--split-file", type=Path, default=None,
                      help="text file of validation scans, one DATASET/SCAN or SCAN per line")
    data.add_argument("--crop-size", type=int, default=None, help="train on random crops of this side (multiple of 32)")
    data.add_argument("--no-augment", action="store_true", help="no rotation, scaling, flips, noise or dropout")
    data.add_argument("--scale", type=float, default=None, help="largest relative scaling (default 0.1)")
    data.add_argument("--noise-std", type=float, default=None, help="largest depth noise, standardized units")
    data.add_argument("--dropout", type=float, default=None, help="largest fraction of pixels replaced as holes")
    data.add_argument("--gain", type=float, default=None,
                      help="heights scaled by up to 1 +- gain (log-uniform; default 0.5)")
    data.add_argument("--tilt", type=float, default=None,
                      help="largest plane added to the heights, standardized units centre to edge (default 0.3)")
    data.add_argument("--no-context", action="store_true",
                      help="train on each scan's roi only (default: a quarter +15 cm of floor, a quarter the "
                           "whole view)")
    data.add_argument("--patch-pixels", type=int, default=None, help="pcnn: patches drawn per batch (default 1024)")
    data.add_argument("--cache-dir", type=Path, default=None, help="frame cache (default ~/.cache/binseg/frames)")
    run = parser.add_argument_group("run")
    run.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.ckpt")
    run.add_argument("--accelerator", default=None, help="Lightning accelerator: auto (default), cpu, gpu")
    run.add_argument("--devices", type=_devices, default=None, help="Lightning devices: auto, N")
    run.add_argument("--num-nodes", type=int, default=None, help="nodes for DDP (torchrun / SLURM)")
    run.add_argument("--strategy", default=None, help="Lightning strategy, e.g. ddp")
    run.add_argument("--num-workers", type=int, default=None, help="data-loading processes (default 0)")
    run.add_argument("--num-threads", type=int, default=None, help="torch CPU threads")
    run.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_preprocess_arguments(parser)
    parser.set_defaults(handler=_run_train)

    export = subparsers.add_parser("export", help="export a checkpoint to ONNX",
                                   description="Export a trained checkpoint to ONNX (dynamic batch) and check "
                                               "onnxruntime against PyTorch.")
    export.add_argument("model", type=Path, help="checkpoint written by `binseg train` (best.pt)")
    export.add_argument("--onnx", type=Path, default=None, metavar="OUT.onnx", help="output file")
    export.add_argument("--frame-size", type=int, default=None, help="frame side (default: the checkpoint's)")
    export.set_defaults(handler=_run_export)
