"""Stage 3 inference: network inputs (the encoded heights, and the slope if the model takes it) -> logits ->
workpiece mask. Works for every registered model
(the patch-wise baseline is swept over every pixel)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from binseg._checks import InputError, NetworkMemoryError
from binseg.network.build import input_channels_of
from binseg.pipeline import logits_to_frame_mask
from binseg.types import BACKGROUND, WORKPIECE


def _as_batch(batch, in_channels: int = 1) -> tuple[torch.Tensor, bool]:
    """(B, C, s, s) or, for C = 1, (s, s) numpy/tensor -> ((B, C, s, s) float32 tensor, was_single_frame)."""
    tensor = torch.as_tensor(np.asarray(batch, dtype=np.float32) if not torch.is_tensor(batch) else batch)
    single = tensor.ndim == 2 and in_channels == 1
    if single:
        tensor = tensor[None, None]
    if tensor.ndim != 4 or tensor.shape[1] != in_channels:
        shapes = "(B, 1, s, s) or (s, s)" if in_channels == 1 else f"(B, {in_channels}, s, s)"
        raise InputError(f"network input must have shape {shapes}, got {tuple(tensor.shape)}")
    return tensor.float(), single


def run_model(model: nn.Module, batch: torch.Tensor) -> torch.Tensor:
    """(B, C, s, s) tensor -> (B, 2, s, s) logits tensor, with the model's own gradient mode."""
    if getattr(model, "is_patchwise", False):
        return model.sweep_logits(batch)
    return model(batch)


def predict_logits(model: nn.Module, batch) -> np.ndarray:
    """Class logits of each frame pixel.

    model : a registered network (put in eval mode here).
    batch : (B, C, s, s) float32 network inputs (numpy or tensor; C the model's input channels,
        len(PreprocessConfig.input_channels)), or one (s, s) frame of a one-channel model.
    Returns (B, 2, s, s) float32 numpy logits (background, workpiece), or (2, s, s) for one frame.
    """
    tensor, single = _as_batch(batch, input_channels_of(model))
    model.eval()
    device = next(model.parameters()).device
    try:
        with torch.inference_mode():
            logits = run_model(model, tensor.to(device)).float().cpu().numpy()
    except (torch.OutOfMemoryError, MemoryError):
        size = tuple(tensor.shape[-2:])
        raise NetworkMemoryError(f"the network ran out of memory on a {size[0]}x{size[1]} frame (batch {len(tensor)}); "
                         "lower --frame-size (with a larger --pixel-size) or the batch size") from None
    return logits[0] if single else logits


def logits_to_mask(logits: np.ndarray, *, threshold: float = 0.5) -> np.ndarray:
    """(..., 2, s, s) logits -> (..., s, s) bool workpiece mask.

    threshold 0.5 is binseg's decision rule (pipeline.logits_to_frame_mask: workpiece logit strictly larger,
    as argmax); another threshold t marks workpiece where the softmax probability is strictly above t.
    """
    logits = np.asarray(logits, dtype=np.float32)
    if threshold == 0.5:
        return logits_to_frame_mask(logits)
    # softmax over two classes == sigmoid of the logit difference
    difference = logits[..., WORKPIECE, :, :] - logits[..., BACKGROUND, :, :]
    return 1.0 / (1.0 + np.exp(-difference)) > threshold


def predict_mask(model: nn.Module, batch, *, threshold: float = 0.5) -> np.ndarray:
    """(B, C, s, s) or (s, s) network inputs -> (B, s, s) or (s, s) bool workpiece mask."""
    return logits_to_mask(predict_logits(model, batch), threshold=threshold)
