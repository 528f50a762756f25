"""Training losses on (B, 2, s, s) logits and (B, s, s) int64 targets (IGNORE = padding / unknown, left out)."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from binseg._checks import InputError
from binseg.types import IGNORE


def class_mean_cross_entropy(logits: torch.Tensor, target: torch.Tensor, *, ignore_index: int = IGNORE) -> torch.Tensor:
    """The paper's loss: per-pixel cross-entropy, averaged within each class, then over the classes present.

    Averaging per class first keeps the (usually smaller) workpiece class from being drowned by background.
    Works for (B, 2, s, s) / (B, s, s) and for patch logits (P, 2) / (P,).
    """
    per_pixel = F.cross_entropy(logits, target, ignore_index=ignore_index, reduction="none")
    class_means = []
    for value in range(logits.shape[1]):
        selected = target == value
        if selected.any():
            class_means.append(per_pixel[selected].mean())
    if not class_means:  # a batch of padding only: a zero that still has a graph
        return logits.sum() * 0.0
    return torch.stack(class_means).mean()


def pixel_cross_entropy(logits: torch.Tensor, target: torch.Tensor, *, ignore_index: int = IGNORE) -> torch.Tensor:
    """Plain cross-entropy averaged over all counted pixels."""
    if not (target != ignore_index).any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits, target, ignore_index=ignore_index)


LOSSES = {"class_mean": class_mean_cross_entropy, "pixel": pixel_cross_entropy}


def get_loss(name: str):
    if name not in LOSSES:
        raise InputError(f"unknown loss {name!r}; choose from: {', '.join(sorted(LOSSES))}")
    return LOSSES[name]
