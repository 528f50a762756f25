"""A wider U-Net that starts as the narrower one it grows from (Net2WiderNet, Chen et al., 2016).

`binseg train --init-from MODEL --base-channels N` with N above the model's own width starts from this: every
new channel copies an old one, and each old channel's outgoing weights are shared among its copies in random
proportions that sum to one. The wider network's logits equal the narrower one's (up to float rounding), and the
copies differ from the first gradient step on, since the weights they feed differ. So a model trained for hours
can take more capacity without starting over, which matters on a CPU-only machine.
"""

from __future__ import annotations

import numpy as np
import torch

from binseg._checks import InputError

#: BatchNorm tensors indexed by output channel.
_NORM_TENSORS = ("weight", "bias", "running_mean", "running_var")


def channel_map(old: int, new: int) -> np.ndarray:
    """Which old channel each of `new` channels copies: the old ones in order, then round again."""
    return np.arange(new) % old


def widen_unet(state: dict, *, old_hyper: dict, base_channels: int, seed: int = 0) -> dict:
    """The state dict of binseg.network.unet.UNet with `base_channels` grown from one with `old_hyper`, computing
    the same function. Separable U-Nets are refused: their depthwise layers cannot share a copy's weights.

    >>> from binseg.network.unet import build_unet
    >>> small = build_unet(base_channels=2, levels=2).state_dict()
    >>> tuple(widen_unet(small, old_hyper={"base_channels": 2, "levels": 2}, base_channels=3)["up.0.0.0.weight"].shape)
    (3, 9, 3, 3)
    """
    old_base = int(old_hyper["base_channels"])
    levels = int(old_hyper.get("levels", 4))
    if old_hyper.get("separable"):
        raise InputError("a separable U-Net cannot be widened; train the wider network from scratch")
    if base_channels < old_base:
        raise InputError(f"a U-Net of {old_base} base channels cannot be narrowed to {base_channels}")
    rng = np.random.default_rng(seed)
    maps = [channel_map(old_base * 2 ** i, base_channels * 2 ** i) for i in range(levels)]
    inputs = np.arange(state["stem.0.weight"].shape[1])
    out = dict(state)

    def conv(prefix: str, source: np.ndarray, target: np.ndarray, norm: str | None) -> None:
        out[f"{prefix}weight"] = _widen_conv(state[f"{prefix}weight"], source, target, rng)
        if norm is not None:
            for name in _NORM_TENSORS:
                out[f"{norm}{name}"] = state[f"{norm}{name}"][torch.from_numpy(target)]

    conv("stem.0.", inputs, maps[0], "stem.1.")
    conv("down.0.1.0.", maps[0], maps[0], "down.0.1.1.")
    for i in range(1, levels):
        conv(f"down.{i}.0.0.", maps[i - 1], maps[i], f"down.{i}.0.1.")
        conv(f"down.{i}.1.0.", maps[i], maps[i], f"down.{i}.1.1.")
    for k, i in enumerate(reversed(range(levels - 1))):
        # The decoder concatenates the upsampled deeper map, then the skip: old channel numbers in that order.
        joined = np.concatenate([maps[i + 1], maps[i] + old_base * 2 ** (i + 1)])
        conv(f"up.{k}.0.0.", joined, maps[i], f"up.{k}.0.1.")
        conv(f"up.{k}.1.0.", maps[i], maps[i], f"up.{k}.1.1.")
    conv("head.", maps[0], np.arange(state["head.weight"].shape[0]), None)
    return out


def _widen_conv(weight: torch.Tensor, source: np.ndarray, target: np.ndarray, rng) -> torch.Tensor:
    """weight (out, in, k, k) -> (len(target), len(source), k, k): row o copies old row target[o]; the columns
    copying one old input channel split its weight in random proportions (per row) that sum to one."""
    rows = weight[torch.from_numpy(target)][:, torch.from_numpy(source)]
    share = rng.uniform(0.25, 1.0, size=(len(target), len(source)))
    totals = np.zeros((len(target), int(source.max()) + 1))
    np.add.at(totals, (slice(None), source), share)
    share = share / totals[:, source]
    return rows * torch.from_numpy(share).to(rows.dtype)[:, :, None, None]
