"""Stage 3's model registry: create_model(arch, **hyper) over a plain name -> builder dict. Torch is
imported here, so the core pipeline never imports this module."""

from __future__ import annotations

import inspect

from torch import nn

from binseg._checks import InputError
from binseg.network.fcn8s import build_fcn8s
from binseg.network.pcnn import build_pcnn
from binseg.network.unet import build_unet

#: Architecture name -> builder taking keyword-only hyperparameters (their defaults live in the builder).
MODELS = {
    "unet": build_unet,
    "fcn8s": build_fcn8s,
    "pcnn": build_pcnn,
}
#: The real-time CPU network that `binseg train` builds unless told otherwise.
DEFAULT_ARCH = "unet"


def model_hyper_defaults(arch: str) -> dict:
    """The hyperparameters of an architecture and their defaults, e.g. {"base_channels": 16, ...}."""
    builder = _builder(arch)
    return {name: p.default for name, p in inspect.signature(builder).parameters.items()}


def resolve_hyper(arch: str, **hyper) -> dict:
    """Every hyperparameter of arch: the defaults updated by hyper (unknown names rejected)."""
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
    return resolved


def create_model(arch: str, **hyper) -> nn.Module:
    """A freshly initialized network.

    arch : a key of MODELS ("unet", "fcn8s", "pcnn").
    hyper : the builder's keyword arguments (see model_hyper_defaults).

    >>> model = create_model("unet", base_channels=4, levels=2)
    >>> type(model).__name__
    'UNet'
    """
    return _builder(arch)(**resolve_hyper(arch, **hyper))


def _builder(arch: str):
    if arch not in MODELS:
        raise InputError(f"unknown arch {arch!r}; choose from: {', '.join(sorted(MODELS))}")
    return MODELS[arch]
