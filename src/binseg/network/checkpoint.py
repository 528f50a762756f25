"""Self-describing model files: architecture, hyperparameters, the whole PreprocessConfig, class names,
training summary and weights, in a torch file of plain types only (loadable with weights_only=True), so
`segment` and `evaluate` rebuild everything from the file alone."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from binseg import __version__
from binseg._checks import InputError
from binseg.config import PreprocessConfig
from binseg.io.atomic import atomic_write_bytes
from binseg.network.build import INPUT_LAYERS, MODELS, create_model, input_channels_of, resolve_hyper, state_shapes
from binseg.network.torchfile import load_plain_torch_file
from binseg.types import CLASS_NAMES

CHECKPOINT_FORMAT = "binseg-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A network rebuilt from a checkpoint, in eval mode, with what it needs to see the same input."""

    model: nn.Module
    arch: str
    hyper: dict
    preprocess: PreprocessConfig
    class_names: tuple[str, ...] = CLASS_NAMES
    meta: dict = field(default_factory=dict)
    path: Path | None = None


def checkpoint_record(model: nn.Module, *, arch: str, hyper: dict, preprocess: PreprocessConfig,
                      meta: dict | None = None, class_names=CLASS_NAMES) -> dict:
    """The plain dict stored on disk (weights as CPU tensors)."""
    if not isinstance(preprocess, PreprocessConfig):
        raise TypeError(f"preprocess must be a PreprocessConfig, got {type(preprocess).__name__}")
    if input_channels_of(model) != len(preprocess.input_channels):
        raise InputError(f"the model takes {input_channels_of(model)} input channels, but preprocess names "
                         f"{len(preprocess.input_channels)} ({','.join(preprocess.input_channels)})")
    return {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "binseg_version": __version__,
            "arch": arch, "hyper": resolve_hyper(arch, **hyper), "preprocess": preprocess.to_json(),
            "class_names": list(class_names), "meta": dict(meta or {}),
            "state_dict": {name: tensor.detach().cpu().clone() for name, tensor in model.state_dict().items()}}


def save_checkpoint(path: Path, model: nn.Module, *, arch: str, hyper: dict, preprocess: PreprocessConfig,
                    meta: dict | None = None) -> Path:
    """Write the model atomically (a crash leaves the old file or none, never half of one)."""
    record = checkpoint_record(model, arch=arch, hyper=hyper, preprocess=preprocess, meta=meta)
    buffer = io.BytesIO()
    torch.save(record, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: Path, *, arch: str | None = None) -> LoadedModel:
    """Rebuild a model from a binseg checkpoint.

    arch : when given, the architecture the caller expects; a checkpoint of another one is refused.
    Raises FileNotFoundError for a missing file, InputError for a damaged, foreign or mismatched one.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    record = load_plain_torch_file(path, what="model", kind="binseg checkpoint",
                                   hint="pass the best.pt written by `binseg train` (not a Lightning .ckpt)")
    if not isinstance(record, dict) or record.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"model {path} must be a binseg checkpoint (format '{CHECKPOINT_FORMAT}'), got a "
                         "foreign torch file; pass the best.pt written by `binseg train`")
    version = record.get("format_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise InputError(f"model {path} must record an integer format_version, got {version!r}; pass the best.pt "
                         "written by `binseg train`")
    if version > CHECKPOINT_VERSION:
        raise InputError(f"model {path} has checkpoint format version {version}, newer than "
                         f"this binseg ({CHECKPOINT_VERSION}); upgrade binseg")
    stored_arch = record.get("arch")
    if not isinstance(stored_arch, str) or stored_arch not in MODELS:
        raise InputError(f"model {path} is of unknown arch {stored_arch!r}; this binseg knows: "
                         f"{', '.join(sorted(MODELS))}")
    if arch is not None and arch != stored_arch:
        raise InputError(f"model {path} is a {stored_arch!r} checkpoint, not {arch!r}; pass a {arch} model")
    hyper, state = record.get("hyper", {}), record.get("state_dict")
    if not isinstance(hyper, dict) or not all(isinstance(name, str) for name in hyper):
        raise InputError(f"model {path} must record its hyperparameters as a dict, got {type(hyper).__name__}")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"model {path} must hold a state_dict of tensors; pass the best.pt written by "
                         "`binseg train`")
    preprocess = _read_preprocess(path, record.get("preprocess"))
    in_channels = len(preprocess.input_channels)
    try:
        # The file's own shapes must be the shapes its hyperparameters build, checked on torch's meta device
        # before anything is allocated: a 5 KB file may not claim a network of gigabytes.
        resolve_hyper(stored_arch, **hyper)  # a stored "in_channels" is refused by name, not taken as the keyword
        expected = state_shapes(stored_arch, in_channels=in_channels, **hyper)
    except InputError as error:
        raise InputError(f"model {path}: {error}") from None
    found = {name: tuple(tensor.shape) for name, tensor in state.items()}
    got, want = found.get(INPUT_LAYERS[stored_arch]), expected[INPUT_LAYERS[stored_arch]]
    if got is not None and len(got) == len(want) and got[1] != want[1] and got[:1] + got[2:] == want[:1] + want[2:]:
        raise InputError(f"model {path} has a first layer for {got[1]} input channels, but its "
                         f"preprocessing names {in_channels} ({','.join(preprocess.input_channels)}); the file is "
                         "damaged or was edited")
    if found != expected:
        raise InputError(f"model {path} claims arch {stored_arch!r} with hyperparameters {hyper} but its weights "
                         f"belong to another architecture or size ({_first_difference(found, expected)})")
    class_names, meta = record.get("class_names", CLASS_NAMES), record.get("meta", {})
    if not isinstance(class_names, (list, tuple)) or len(class_names) != 2 or not all(
            isinstance(name, str) for name in class_names):
        raise InputError(f"model {path} must name its 2 classes, got {class_names!r:.80}")
    if not isinstance(meta, dict):
        raise InputError(f"model {path} must record its meta data as a dict, got {type(meta).__name__}")
    model = create_model(stored_arch, in_channels=in_channels, **hyper)
    model.load_state_dict(state, strict=True)
    model.eval()
    return LoadedModel(model=model, arch=stored_arch, hyper=resolve_hyper(stored_arch, **hyper),
                       preprocess=preprocess, class_names=tuple(class_names), meta=dict(meta), path=path)


def _first_difference(found: dict, expected: dict) -> str:
    missing, extra = sorted(set(expected) - set(found)), sorted(set(found) - set(expected))
    if missing:
        return f"no tensor {missing[0]!r}"
    if extra:
        return f"unexpected tensor {extra[0]!r}"
    name = next(name for name in expected if found[name] != expected[name])
    return f"{name} has shape {found[name]}, the hyperparameters give {expected[name]}"


def _read_preprocess(path: Path, record) -> PreprocessConfig:
    if not isinstance(record, dict):
        raise InputError(f"model {path} has no preprocessing record, so its input frames cannot be rebuilt; pass "
                         "a best.pt written by `binseg train`")
    try:
        return PreprocessConfig.from_json(_tuple_roi(record))
    except (InputError, TypeError, ValueError) as error:
        raise InputError(f"model {path} has a damaged preprocessing record ({error}); pass a best.pt written "
                         "by `binseg train`") from None


def _tuple_roi(preprocess: dict) -> dict:
    record = dict(preprocess)
    if isinstance(record.get("roi"), list):
        record["roi"] = tuple(record["roi"])
    return record
