"""Every training option, declared once: TrainConfig's fields carry their default (the dataclass) and their
command-line flag (field metadata), from which `binseg train`'s parser and the options it passes to train()
are derived. Two recipes give the values of the options not given: "realtime" (the dataclass defaults and
REALTIME_PREPROCESS, the CPU real-time setting) and "paper" (PAPER_TRAIN and PAPER_PREPROCESS, the paper's
training exactly). Imports neither torch nor Lightning, so building the CLI stays cheap."""

from __future__ import annotations

import argparse
import json
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from binseg._checks import InputError
from binseg.config import REALTIME_PREPROCESS, PreprocessConfig

#: The parser's argument groups, in the order `binseg train --help` lists them.
GROUPS = {"recipe": "recipe", "model": "model", "optimisation": "optimisation", "data": "data", "run": "run"}
#: `--recipe` names; the first is the default.
RECIPES = ("realtime", "paper")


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


def _option(default, group: str, help: str | None = None, *, flags: tuple[str, ...] = (), negate: bool = False,
            show_default: bool = False, default_factory=None, **argparse_options):
    """A TrainConfig field and its flag. flags : names (default --field-name). negate : a bool that is on
    by default and turned off by --no-NAME. show_default : append "(default X)" to the help. Other keywords
    go to argparse's add_argument (type, choices, metavar, action)."""
    cli = {"group": group, "help": help, "flags": flags, "negate": negate, "show_default": show_default,
           "argparse": argparse_options}
    if default_factory is not None:
        return field(default_factory=default_factory, metadata={"cli": cli})
    return field(default=default, metadata={"cli": cli})


@dataclass(frozen=True)
class TrainConfig:
    """Every training option and its default: the "realtime" recipe (make_train_config applies "paper").

    arch, hyper : the network (binseg.network.build); hyper defaults are the builder's.
    crop_size : train on random crops of this side (a multiple of 32) of the frames; None = whole frames.
    augment : rotation, scaling (by up to +-scale), flips, depth noise and dropout (see training.dataset).
    gain, tilt : height augmentation (see training.dataset.Augmentation).
    context : vary the floor shown around the bin in training scans (training.dataset.CONTEXT_MARGINS); view
        "whole" only (a "bin" frame is what segment frames, the located bin).
    view : training.dataset.VIEWS.
    calibrate : best.pt gets the decision margin that `binseg calibrate` would measure on the validation scans.
    cell : a cell.json (binseg.localization): frames cover its roi, labels outside its interior are
        background; the checkpoint keeps the preprocessing without the roi (segment with --cell).
    max_minutes : stop after this wall time (the best checkpoint so far is kept).
    init_from : a binseg checkpoint whose weights start the run (fine-tuning, e.g. the shipped model on a
        cell's own auto-labelled scans); its arch and hyperparameters must match.
    cache_dir : where preprocessed frames are cached; None = ~/.cache/binseg/frames.
    resume : continue from <out>/checkpoints/last.ckpt when it exists.
    accelerator, devices, num_nodes, strategy : Lightning Trainer device flags.
    """

    recipe: str = _option("realtime", "recipe", "the defaults of every option not given: realtime (the CPU real-time "
                          "U-Net, default) or paper (the paper's training exactly; see --help's description)",
                          choices=RECIPES)
    arch: str = _option("unet", "model", "network", show_default=True, choices=("unet", "fcn8s", "pcnn"))
    hyper: dict = _option(None, "model", "network hyperparameter, repeatable (e.g. base_channels=16)",
                          default_factory=dict, type=_hyper_value, action="append", metavar="NAME=VALUE")
    epochs: int = _option(350, "optimisation", "maximum epochs", show_default=True, type=int)
    batch_size: int = _option(12, "optimisation", "frames per batch", show_default=True, type=int)
    learning_rate: float = _option(1e-5, "optimisation", "Adam step size", show_default=True,
                                   flags=("--learning-rate", "--lr"), type=float)
    loss: str = _option("class_mean", "optimisation", "class_mean: cross-entropy averaged per class, then over "
                        "the classes, as in the paper; pixel: averaged over the pixels", show_default=True, choices=("class_mean", "pixel"))
    scheduler: str = _option("plateau", "optimisation", "plateau: halve the learning rate when the validation loss "
                             "stalls for 4 epochs; none: a fixed learning rate, as in the paper", show_default=True,
                             choices=("plateau", "none"))
    val_fraction: float = _option(0.1, "data", "seeded random validation share", show_default=True, type=float)
    split_file: Path | None = _option(None, "data", "text file of validation scans, one DATASET/SCAN or SCAN per "
                                      "line", type=Path)
    seed: int = _option(0, "optimisation", type=int)
    crop_size: int | None = _option(None, "data", "train on random crops of this side (multiple of 32)", type=int)
    augment: bool = _option(True, "data", "no rotation, scaling, flips, noise or dropout", negate=True)
    scale: float = _option(0.1, "data", "largest relative scaling", show_default=True, type=float)
    noise_std: float = _option(0.02, "data", "largest depth noise, standardized units", show_default=True,
                               type=float)
    dropout: float = _option(0.02, "data", "largest fraction of pixels replaced as holes", show_default=True,
                             type=float)
    gain: float = _option(0.5, "data", "heights scaled by up to 1 +- gain (log-uniform)", show_default=True,
                          type=float)
    tilt: float = _option(0.3, "data", "largest plane added to the heights, standardized units centre to edge",
                          show_default=True, type=float)
    context: bool = _option(True, "data", "train on each scan's roi only (default: a quarter +15 cm of floor, a "
                            "quarter the whole view)", negate=True)
    view: str = _option("bin", "data", "what a training frame shows: bin, as `segment` frames each scan (the "
                        "bin located in it: its roi and floor, the loss on its interior only; the whole view where "
                        "none is found); whole, the whole view (the frames of models before stage 8)",
                        show_default=True, choices=("bin", "whole"))
    cell: Path | None = _option(None, "data", "cell.json from `binseg cell`: train on its roi, with every point "
                                "outside its bin interior background (as `segment --cell` labels it; segment "
                                "with the same --cell)", type=Path)
    prior_in_loss: bool = _option(False, "data", "train with the height prior's vote in place: the loss sees the "
                                  "logits after the --init-from model's calibrated prior is added "
                                  "(binseg.height_prior; view bin only), so the network learns what the prior "
                                  "leaves to it",
                                  action="store_true")
    padding_label: str = _option("ignore", "data", "the frame padding's label in the loss: ignore (left out) "
                                 "or background, as in the paper", show_default=True, choices=("ignore", "background"))
    calibrate: bool = _option(True, "run", "keep best.pt's decision margin at 0 (argmax) instead of calibrating it on "
                              "the validation scans as `binseg calibrate` does", negate=True)
    patch_pixels: int = _option(1024, "data", "pcnn: patches drawn per batch", show_default=True, type=int)
    max_minutes: float | None = _option(None, "optimisation", "stop after this wall time", type=float)
    cache_dir: Path | None = _option(None, "data", "frame cache (default ~/.cache/binseg/frames)", type=Path)
    resume: bool = _option(False, "run", "continue from OUT/checkpoints/last.ckpt", action="store_true")
    pretrained_backbone: Path | None = _option(None, "model", "fcn8s: torchvision vgg16 ImageNet weights (.pth) to "
                                               "start from; never downloaded", type=Path, metavar="FILE")
    init_from: Path | None = _option(None, "model", "start from this binseg checkpoint's weights (fine-tune, e.g. "
                                     "the shipped model on your cell's scans); its arch, hyperparameters and "
                                     "preprocessing come with it unless flags (or --recipe) say otherwise",
                                     type=Path, metavar="MODEL.pt")
    accelerator: str = _option("auto", "run", "Lightning accelerator: auto, cpu, gpu", show_default=True)
    devices: str | int = _option("auto", "run", "Lightning devices: auto, N", type=_devices)
    num_nodes: int = _option(1, "run", "nodes for DDP (torchrun / SLURM)", type=int)
    strategy: str = _option("auto", "run", "Lightning strategy, e.g. ddp")
    num_workers: int = _option(0, "run", "data-loading processes", show_default=True, type=int)
    num_threads: int | None = _option(None, "run", "torch CPU threads", type=int)
    progress: bool = _option(True, "run", "no progress bars", negate=True)

    def to_json(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


#: The paper's training (Khalid et al. 2019, Section IV-D and V): FCN-8s on VGG16, Adam with a fixed learning
#: rate of 1e-5, batch 12, 350 epochs, class-averaged cross-entropy with the padding as background, a 10 %
#: validation split, the lowest validation loss kept, and flips, scaling and rotation as the only augmentation.
#: Every value is spelled out, so that a change of the realtime defaults never changes this recipe.
PAPER_TRAIN = {"arch": "fcn8s", "epochs": 350, "batch_size": 12, "learning_rate": 1e-5, "scheduler": "none",
               "loss": "class_mean", "padding_label": "background", "val_fraction": 0.1, "crop_size": None,
               "augment": True, "scale": 0.1, "noise_std": 0.0, "dropout": 0.0, "gain": 0.0, "tilt": 0.0,
               "context": False, "view": "whole", "calibrate": False,
               "max_minutes": None}
#: The paper's preprocessing: 800 x 800 frames, r = 1 mm with the 2r rule, blur-5 filling, standardization
#: over the whole zero-padded frame.
PAPER_PREPROCESS = PreprocessConfig(pixel_size=0.001, pixel_size_rule="paper", frame_size=800, fill_kernel=5,
                                    standardize_over="frame")
_RECIPE_TRAIN = {"realtime": {}, "paper": PAPER_TRAIN}
_RECIPE_PREPROCESS = {"realtime": REALTIME_PREPROCESS, "paper": PAPER_PREPROCESS}


def _check_recipe(recipe: str) -> str:
    if recipe not in RECIPES:
        raise InputError(f"unknown recipe {recipe!r}; choose from: {', '.join(RECIPES)}")
    return recipe


def recipe_preprocess(recipe: str = "realtime") -> PreprocessConfig:
    """The preprocessing a recipe starts from (command-line preprocessing flags change it)."""
    return _RECIPE_PREPROCESS[_check_recipe(recipe)]


def _default(config_field, recipe: str = "realtime"):
    if config_field.name in _RECIPE_TRAIN[recipe]:
        return _RECIPE_TRAIN[recipe][config_field.name]
    return config_field.default_factory() if config_field.default is MISSING else config_field.default


def _default_text(config_field) -> str:
    """"(default X)", or "(default X; --recipe paper: Y)" where the paper recipe differs."""
    default, paper = _default(config_field), _default(config_field, "paper")
    return f"(default {default})" if paper == default else f"(default {default}; --recipe paper: {paper})"


def add_train_arguments(groups: dict[str, argparse._ArgumentGroup], *, before: dict | None = None) -> None:
    """Add one flag per TrainConfig field to the named argument groups (GROUPS' keys). Value flags default
    to None, so only the options given reach train() and every default stays in TrainConfig.

    before : field name -> function(group) adding arguments just before that field's flag (CLI shortcuts)."""
    for config_field in fields(TrainConfig):
        cli = config_field.metadata["cli"]
        group = groups[cli["group"]]
        if before and config_field.name in before:
            before[config_field.name](group)
        name = config_field.name.replace("_", "-")
        if cli["negate"]:
            help_text = cli["help"]
            if _default(config_field, "paper") != _default(config_field):
                help_text += " (--recipe paper does this)"
            group.add_argument(f"--no-{name}", dest=config_field.name, action="store_false", default=None,
                               help=help_text)
            continue
        help_text = cli["help"]
        if cli["show_default"] or _default(config_field, "paper") != _default(config_field):
            help_text = f"{help_text} {_default_text(config_field)}"
        group.add_argument(*(cli["flags"] or (f"--{name}",)), dest=config_field.name, default=None, help=help_text,
                           **cli["argparse"])


def train_options_from_args(args: argparse.Namespace) -> dict:
    """The TrainConfig fields given on the command line (a flag left out keeps the dataclass default)."""
    options = {}
    for config_field in fields(TrainConfig):
        value = getattr(args, config_field.name)
        if value is None:
            continue
        options[config_field.name] = dict(value) if config_field.name == "hyper" else value
    return options


def make_train_config(**options) -> TrainConfig:
    """The TrainConfig of options (TrainConfig field names), the others taken from options' recipe
    (default "realtime": the dataclass defaults; "paper": PAPER_TRAIN)."""
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise InputError(f"unknown training option {unknown[0]!r}; choose from: {', '.join(sorted(known))}")
    recipe = _check_recipe(options.get("recipe", "realtime"))
    config = TrainConfig(**{**_RECIPE_TRAIN[recipe], **options})
    for name in ("epochs", "batch_size"):
        if getattr(config, name) < 1:
            raise InputError(f"{name.replace('_', ' ')} must be at least 1, got {getattr(config, name)}")
    if not config.learning_rate > 0:
        raise InputError(f"learning rate must be positive, got {config.learning_rate}")
    if config.crop_size is not None:
        from binseg._checks import check_frame_size

        check_frame_size(config.crop_size)
    from binseg.network.build import resolve_hyper, state_shapes

    resolve_hyper(config.arch, **config.hyper)  # "in_channels" refused by name (state_shapes takes it as a keyword)
    state_shapes(config.arch, **config.hyper)  # unknown, out-of-range or too large hyperparameters, before any work
    if config.pretrained_backbone is not None and config.arch != "fcn8s":
        raise InputError(f"a pretrained backbone is a VGG16 for arch fcn8s, got arch {config.arch!r}")
    return config
