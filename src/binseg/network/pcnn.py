"""The paper's patch-wise baseline (its reference [janik2018icra]): a small CNN that classifies the centre
pixel of a k x k patch. forward: (B, 1, k, k) patches -> (B, 2) logits. sweep_logits: (B, 1, s, s)
frame -> (B, 2, s, s) by classifying every pixel's patch, in batches (slow by design: that is the point
of the comparison with the FCN).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from binseg._checks import InputError


class PatchCNN(nn.Module):
    """Three conv + pool stages and two fully connected layers on a k x k patch.

    Parameters
    ----------
    patch_size : k, odd, so that the patch has a centre pixel.
    channels : width of the first conv stage (doubled at each stage).
    """

    is_patchwise = True

    def __init__(self, patch_size: int = 17, channels: int = 16):
        super().__init__()
        if isinstance(patch_size, bool) or int(patch_size) != patch_size or patch_size < 3 or patch_size % 2 == 0:
            raise InputError(f"patch size must be an odd integer >= 3, got {patch_size!r}")
        self.patch_size = int(patch_size)
        widths = (channels, 2 * channels, 4 * channels)
        layers: list[nn.Module] = []
        previous = 1
        for width in widths:
            layers += [nn.Conv2d(previous, width, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2, ceil_mode=True)]
            previous = width
        self.features = nn.Sequential(*layers)
        side = self.patch_size
        for _ in widths:
            side = (side + 1) // 2
        self.classifier = nn.Sequential(nn.Flatten(), nn.Linear(previous * side * side, 64), nn.ReLU(inplace=True),
                                        nn.Linear(64, 2))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.features(patches))

    def sweep_logits(self, frames: torch.Tensor, *, batch_size: int = 4096) -> torch.Tensor:
        """(B, 1, s, s) -> (B, 2, s, s): the logits of every pixel's patch (zero padding = the frame's
        standardized padding value beyond the border)."""
        count, _, rows, cols = frames.shape
        half = self.patch_size // 2
        padded = F.pad(frames, (half, half, half, half))
        out = frames.new_empty((count, 2, rows, cols))
        for index in range(count):
            # (k, k) windows of every pixel as a strided view; copied batch by batch to bound memory.
            windows = padded[index, 0].unfold(0, self.patch_size, 1).unfold(1, self.patch_size, 1)
            windows = windows.reshape(rows * cols, 1, self.patch_size, self.patch_size)
            flat = out.new_empty((rows * cols, 2))
            for start in range(0, rows * cols, batch_size):
                flat[start:start + batch_size] = self(windows[start:start + batch_size].contiguous())
            out[index] = flat.T.reshape(2, rows, cols)
        return out


def extract_patches(frames: torch.Tensor, batch_index: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                    patch_size: int) -> torch.Tensor:
    """(P, 1, k, k) patches of frames (B, 1, s, s) centred on the pixels (batch_index, rows, cols)."""
    half = patch_size // 2
    padded = F.pad(frames, (half, half, half, half))
    offsets = torch.arange(patch_size, device=frames.device)
    row_index = (rows[:, None] + offsets[None, :])[:, :, None]
    col_index = (cols[:, None] + offsets[None, :])[:, None, :]
    return padded[batch_index[:, None, None], 0, row_index, col_index][:, None]


def build_pcnn(*, patch_size: int = 17, channels: int = 16, in_channels: int = 1) -> PatchCNN:
    if in_channels != 1:
        # Its patches are cut from channel 0 (extract_patches, sweep_logits): the baseline sees heights only.
        raise InputError(f"arch 'pcnn' (the patch-wise baseline) takes the height channel only, got {in_channels} "
                         "input channels; train unet or fcn8s with --input-channels height,slope")
    return PatchCNN(patch_size=patch_size, channels=channels)
