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
from binseg.network.build import MODELS, create_model, resolve_hyper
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
    if record.get("format_version", 0) > CHECKPOINT_VERSION:
        raise InputError(f"model {path} has checkpoint format version {record['format_version']}, newer than "
                         f"this binseg ({CHECKPOINT_VERSION}); upgrade binseg")
    stored_arch = record.get("arch")
    if stored_arch not in MODELS:
        raise InputError(f"model {path} is of unknown arch {stored_arch!r}; this binseg knows: "
                         f"{', '.join(sorted(MODELS))}")
    if arch is not None and arch != stored_arch:
        raise InputError(f"model {path} is a {stored_arch!r} checkpoint, not {arch!r}; pass a {arch} model")
    model = create_model(stored_arch, **record.get("hyper", {}))
    try:
        model.load_state_dict(record["state_dict"], strict=True)
    except (KeyError, RuntimeError) as error:
        raise InputError(f"model {path} claims arch {stored_arch!r} but its weights belong to another "
                         f"architecture ({str(error).splitlines()[0][:200]})") from None
    model.eval()
    return LoadedModel(model=model, arch=stored_arch, hyper=dict(record["hyper"]),
                       preprocess=PreprocessConfig.from_json(_tuple_roi(record["preprocess"])),
                       class_names=tuple(record.get("class_names", CLASS_NAMES)), meta=dict(record.get("meta", {})),
                       path=path)


def _tuple_roi(preprocess: dict) -> dict:
    record = dict(preprocess)
    if record.get("roi") is not None:
        record["roi"] = tuple(record["roi"])
    return record
