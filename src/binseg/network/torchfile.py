"""Reading torch files that binseg did not necessarily write (checkpoints, Lightning .ckpt, backbones) as
data only: torch's weights-only unpickler, and an error message of our own."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

from binseg._checks import InputError


def load_plain_torch_file(path: Path, *, what: str, kind: str = "torch file", hint: str):
    """torch.load(path, weights_only=True) on the CPU; when it fails, the InputError
    "<what> <path> is not a readable <kind> (<reason>); <hint>".

    A file that needs more than tensors and plain containers is refused, never executed. torch's own text is
    not passed on: it advises re-running with weights_only=False, which would run the file's code.
    """
    import torch

    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols; the refusal below says it all
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        reason = "it holds Python objects beyond tensors and plain data, which binseg never loads as they can run code"
    except Exception as error:  # torch raises RuntimeError, EOFError, OSError... for damaged or foreign bytes
        reason = f"damaged or not a torch file: {type(error).__name__}"
    raise InputError(f"{what} {path} is not a readable {kind} ({reason}); {hint}")
