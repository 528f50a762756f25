"""`binseg train` and `binseg export`: thin handlers over binseg.training.train and
binseg.network.export.export_onnx. Lightning and torch are imported only inside the handlers."""

from __future__ import annotations

from pathlib import Path

from binseg._checks import InputError
from binseg.training.options import GROUPS, add_train_arguments


def resolve_train_args(args):
    """(train() options, PreprocessConfig) of parsed `binseg train` arguments: the options given, and the
    recipe's preprocessing changed by the preprocessing flags given."""
    from binseg.cli_args import preprocess_config_from_args
    from binseg.training.options import make_train_config, recipe_preprocess, train_options_from_args

    options = train_options_from_args(args)
    base = recipe_preprocess(options.get("recipe", "realtime"))
    if options.get("init_from") is not None and "recipe" not in options:
        base = _inherit_start_model(options, args)
    if args.base_channels is not None:
        arch = make_train_config(**{k: v for k, v in options.items() if k in ("recipe", "arch")}).arch
        options.setdefault("hyper", {}).setdefault("channels" if arch == "pcnn" else "base_channels",
                                                   args.base_channels)
    return options, preprocess_config_from_args(args, base=base)


def _inherit_start_model(options: dict, args):
    """Fine-tuning (--init-from) starts from the model's own network and preprocessing: its arch, its
    hyperparameters (unless --arch names another, or --hyper / --base-channels are given) and its
    PreprocessConfig (input, channels, pixel size, frame), which preprocessing flags given still change.
    Returns that PreprocessConfig."""
    from binseg.network.checkpoint import load_checkpoint

    start = load_checkpoint(Path(options["init_from"]))
    options.setdefault("arch", start.arch)
    if options["arch"] == start.arch and "hyper" not in options and args.base_channels is None:
        options["hyper"] = dict(start.hyper)
    return start.preprocess


def _run_train(args) -> int:
    from binseg.training import train

    options, preprocess = resolve_train_args(args)
    best = train(data=args.data, out=args.out, preprocess=preprocess, **options)
    if best is None:  # a DDP rank other than 0: rank 0 reports
        return 0
    from binseg.network.checkpoint import load_checkpoint

    loaded = load_checkpoint(best)
    calibration = loaded.meta.get("calibration")
    prior = f", height prior {loaded.meta['height_prior_bias']:g}" if "height_prior_bias" in loaded.meta else ""
    margin = (f", decision margin {loaded.meta['decision_margin']:g}{prior} calibrated on {calibration['num_scans']} "
              "validation scans") if calibration else ""
    print(f"best {loaded.arch} checkpoint (val loss {loaded.meta.get('best_val_loss', float('nan')):.4f}, "
          f"epoch {loaded.meta.get('epoch')}{margin}) -> {best}")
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
    channels = len(loaded.preprocess.input_channels)
    check = np.random.default_rng(0).normal(size=(1, channels, size, size)).astype(np.float32)
    difference = float(np.abs(OnnxModel(path).predict_logits(check) - predict_logits(loaded.model, check)).max())
    print(f"exported {loaded.arch} (checked on {size}x{size} frames; dynamic batch and frame axes) -> {path}; "
          f"max |onnxruntime - torch| = {difference:.2e}")
    return 0


def register(subparsers) -> None:
    from binseg.cli_args import add_preprocess_arguments
    from binseg.training.options import recipe_preprocess

    parser = subparsers.add_parser(
        "train", help="train a network on labelled datasets",
        description="Train a segmentation network on one or more labelled dataset folders (mixed). Two recipes "
                    "set the defaults. realtime (the default): the CPU real-time U-Net on 256-pixel frames with "
                    "2 mm pixels and rule auto, augmentation with noise, dropout, height gain, tilt and floor "
                    "context, the learning rate halved when the validation loss stalls. paper (--recipe paper): "
                    "the paper's training exactly: FCN-8s on VGG16 (ImageNet weights from --pretrained-backbone "
                    "when given), 800-pixel frames, r = 1 mm with the 2r rule, standardization over the whole "
                    "padded frame, padding labelled background, class-averaged cross-entropy, Adam with a fixed "
                    "learning rate of 1e-5, batch 12, 350 epochs, a 10 % validation split, flips, scaling and "
                    "rotation only. Flags given change either recipe; each flag's help shows both defaults. "
                    "Writes OUT/best.pt (lowest validation loss) and OUT/last.pt, self-describing checkpoints "
                    "that `segment` and `evaluate` use alone, plus logs, curves.png and Lightning checkpoints "
                    "for --resume (see docs/NETWORKS.md).")
    parser.add_argument("data", type=Path, nargs="+", help="dataset folders (binseg layout or a PhoXi folder)")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    groups = {key: parser.add_argument_group(title) for key, title in GROUPS.items()}
    # --base-channels is a shortcut into hyper, not an option of its own; it is listed after --hyper.
    add_train_arguments(groups, before={"pretrained_backbone": lambda group: group.add_argument(
        "--base-channels", type=int, default=None, help="shortcut for --hyper base_channels=N (unet, fcn8s; channels for pcnn)")})
    add_preprocess_arguments(parser, defaults={"default": recipe_preprocess("realtime"),
                                               "--recipe paper": recipe_preprocess("paper")})
    parser.set_defaults(handler=_run_train)

    export = subparsers.add_parser("export", help="export a checkpoint to ONNX",
                                   description="Export a trained checkpoint to ONNX (dynamic batch) and check "
                                               "onnxruntime against PyTorch.")
    export.add_argument("model", type=Path, help="checkpoint written by `binseg train` (best.pt)")
    export.add_argument("--onnx", type=Path, default=None, metavar="OUT.onnx", help="output file")
    export.add_argument("--frame-size", type=int, default=None, help="frame side (default: the checkpoint's)")
    export.set_defaults(handler=_run_export)
