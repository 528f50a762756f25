"""`binseg train` and `binseg export`: thin handlers over binseg.training.train and
binseg.network.export.export_onnx. Lightning and torch are imported only inside the handlers."""

from __future__ import annotations

from pathlib import Path

from binseg._checks import InputError
from binseg.training.options import GROUPS, add_train_arguments


def _run_train(args) -> int:
    from binseg.cli_args import preprocess_config_from_args
    from binseg.config import REALTIME_PREPROCESS
    from binseg.training import train
    from binseg.training.options import train_options_from_args

    options = train_options_from_args(args)
    if args.base_channels is not None:
        options.setdefault("hyper", {}).setdefault("channels" if args.arch == "pcnn" else "base_channels",
                                                   args.base_channels)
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
    from binseg.cli_args import add_preprocess_arguments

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
    groups = {key: parser.add_argument_group(title) for key, title in GROUPS.items()}
    # --base-channels is a shortcut into hyper, not an option of its own; it is listed after --hyper.
    add_train_arguments(groups, before={"pretrained_backbone": lambda group: group.add_argument(
        "--base-channels", type=int, default=None, help="shortcut for --hyper base_channels=N (unet; channels for pcnn)")})
    add_preprocess_arguments(parser)
    parser.set_defaults(handler=_run_train)

    export = subparsers.add_parser("export", help="export a checkpoint to ONNX",
                                   description="Export a trained checkpoint to ONNX (dynamic batch) and check "
                                               "onnxruntime against PyTorch.")
    export.add_argument("model", type=Path, help="checkpoint written by `binseg train` (best.pt)")
    export.add_argument("--onnx", type=Path, default=None, metavar="OUT.onnx", help="output file")
    export.add_argument("--frame-size", type=int, default=None, help="frame side (default: the checkpoint's)")
    export.set_defaults(handler=_run_export)
