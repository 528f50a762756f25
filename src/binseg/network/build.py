"""Stage 3's model registry: create_model(arch, **hyper) over a plain name -> builder dict. Torch is
imported here, so the core pipeline never imports this module."""

from __future__ import annotations

import inspect

import torch
from torch import nn

from binseg._checks import InputError
from binseg.network.fcn8s import build_fcn8s
from binseg.network.pcnn import build_pcnn
from binseg.network.unet import build_unet
from binseg.types import NETWORK_STRIDE

#: Architecture name -> builder taking keyword-only hyperparameters (their defaults live in the builder).
MODELS = {
    "unet": build_unet,
    "fcn8s": build_fcn8s,
    "pcnn": build_pcnn,
}
#: Inclusive bounds of the numeric hyperparameters. A U-Net level halves the map and frames are multiples of
#: NETWORK_STRIDE = 2**5, so at most 6 levels (5 with a stride-2 stem); widths above these train on no machine.
HYPER_RANGES = {
    "unet": {"base_channels": (1, 256), "levels": (1, 6), "stem_stride": (1, 2)},
    "fcn8s": {"fc_channels": (1, 4096), "dropout": (0.0, 0.99), "base_channels": (1, 64)},
    "pcnn": {"patch_size": (3, 65), "channels": (1, 256)},
}
#: Most parameters binseg builds: FCN-8s with VGG16's fc width, the paper's largest network, has 134 million.
MAX_PARAMETERS = 200_000_000
#: The real-time CPU network that `binseg train` builds unless told otherwise.
DEFAULT_ARCH = "unet"
#: The weight of each architecture's first convolution, (out, C, k, k): the one layer that sees the C input
#: channels (widen_input).
INPUT_LAYERS = {"unet": "stem.0.weight", "fcn8s": "features.0.weight", "pcnn": "features.0.weight"}
#: The builders' argument for the number of input channels. It is not a hyperparameter: it follows the
#: preprocessing (PreprocessConfig.input_channels), which the checkpoint stores.
_IN_CHANNELS = "in_channels"


def model_hyper_defaults(arch: str) -> dict:
    """The hyperparameters of an architecture and their defaults, e.g. {"base_channels": 16, ...}."""
    builder = _builder(arch)
    return {name: p.default for name, p in inspect.signature(builder).parameters.items() if name != _IN_CHANNELS}


def resolve_hyper(arch: str, **hyper) -> dict:
    """Every hyperparameter of arch: the defaults updated by hyper (unknown names rejected)."""
    if _IN_CHANNELS in hyper:
        raise InputError("in_channels is not a hyperparameter: the network takes one channel per input channel of "
                         "the preprocessing; pass --input-channels height,slope instead")
    defaults = model_hyper_defaults(arch)
    unknown = sorted(set(hyper) - set(defaults))
    if unknown:
        raise InputError(f"unknown hyperparameter {unknown[0]!r} for arch {arch!r}; choose from: "
                         f"{', '.join(sorted(defaults)) or 'none'}")
    resolved = dict(defaults)
    for name, value in hyper.items():
        default = defaults[name]
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise InputError(f"hyperparameter {name} must be true or false, got {value!r}")
        elif isinstance(default, (int, float)) and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise InputError(f"hyperparameter {name} must be a number, got {value!r}")
        elif isinstance(default, int) and int(value) != value:
            raise InputError(f"hyperparameter {name} must be an integer, got {value!r}")
        resolved[name] = type(default)(value) if isinstance(default, (int, float)) else value
        low, high = HYPER_RANGES.get(arch, {}).get(name, (None, None))
        if low is not None and not low <= resolved[name] <= high:
            raise InputError(f"hyperparameter {name} of arch {arch!r} must be in {low}..{high}, got {value!r}")
    if arch == "unet" and 2 ** (resolved["levels"] - 1) * resolved["stem_stride"] > NETWORK_STRIDE:
        raise InputError(f"hyperparameter levels must be at most {6 - resolved['stem_stride'] + 1} with stem_stride "
                         f"{resolved['stem_stride']} (the coarsest level may shrink the frame at most "
                         f"{NETWORK_STRIDE} times), got {resolved['levels']}")
    return resolved


def state_shapes(arch: str, *, in_channels: int = 1, **hyper) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor in the state dict of create_model(arch, in_channels=..., **hyper), found
    without allocating it (the network is built on torch's meta device). InputError if it would have more than
    MAX_PARAMETERS parameters.

    >>> state_shapes("unet", base_channels=4, levels=2)["head.weight"]
    (2, 4, 1, 1)
    """
    resolved = resolve_hyper(arch, **hyper)
    with torch.device("meta"):
        skeleton = _builder(arch)(**_with_channels(resolved, in_channels))
    num_parameters = sum(parameter.numel() for parameter in skeleton.parameters())
    if num_parameters > MAX_PARAMETERS:
        raise InputError(f"arch {arch!r} with {resolved} would have {num_parameters:,} parameters, more than the "
                         f"{MAX_PARAMETERS:,} binseg builds; choose smaller hyperparameters")
    return {name: tuple(tensor.shape) for name, tensor in skeleton.state_dict().items()}


def create_model(arch: str, *, in_channels: int = 1, **hyper) -> nn.Module:
    """A freshly initialized network: (B, in_channels, s, s) float32 -> (B, 2, s, s) logits.

    arch : a key of MODELS ("unet", "fcn8s", "pcnn").
    in_channels : C, len(PreprocessConfig.input_channels) (1: the heights alone).
    hyper : the builder's keyword arguments (see model_hyper_defaults).

    >>> model = create_model("unet", base_channels=4, levels=2)
    >>> type(model).__name__
    'UNet'
    """
    resolved = resolve_hyper(arch, **hyper)
    state_shapes(arch, in_channels=in_channels, **resolved)  # refuses a network too large to build before allocating it
    return _builder(arch)(**_with_channels(resolved, in_channels))


def input_channels_of(model: nn.Module) -> int:
    """C of a registered network's (B, C, s, s) input: the input channels of its first convolution."""
    return next(module for module in model.modules() if isinstance(module, nn.Conv2d)).in_channels


def widen_input(state: dict, *, arch: str, in_channels: int) -> dict:
    """A state dict whose first convolution (INPUT_LAYERS) takes in_channels channels: the weights of the
    channels it had, then zeros for the new ones, so that the network's logits do not change whatever the new
    channels hold (until training moves the new weights). Every other tensor is the same.

    >>> state = create_model("unet", base_channels=4, levels=2).state_dict()
    >>> tuple(widen_input(state, arch="unet", in_channels=2)["stem.0.weight"].shape)
    (4, 2, 3, 3)
    """
    name = INPUT_LAYERS[arch]
    weight = state[name]
    if weight.shape[1] > in_channels:
        raise InputError(f"a network with {weight.shape[1]} input channels cannot be narrowed to {in_channels}")
    extra = weight.new_zeros((weight.shape[0], in_channels - weight.shape[1], *weight.shape[2:]))
    return {**state, name: torch.cat([weight, extra], dim=1)}


def _with_channels(resolved: dict, in_channels: int) -> dict:
    if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels < 1:
        raise InputError(f"in_channels must be a positive integer, got {in_channels!r}")
    return {**resolved, _IN_CHANNELS: in_channels} if in_channels != 1 else resolved


def _builder(arch: str):
    if arch not in MODELS:
        raise InputError(f"unknown arch {arch!r}; choose from: {', '.join(sorted(MODELS))}")
    return MODELS[arch]
