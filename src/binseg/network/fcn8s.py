"""The paper's network (Section IV-D): FCN-8s on a VGG16 encoder, one input channel (standardized height; or
two: heights and slope), two classes. (B, C, s, s) float32 -> (B, 2, s, s) logits, s a multiple of 32.

Encoder parameter names equal torchvision's ``vgg16`` (``features.<index>.weight``), so its ImageNet weights
load from a local file with :func:`load_vgg16_backbone`; fc6/fc7 are the classifier's first two layers
recast as 7x7 and 1x1 convolutions (the FCN paper's "convolutionalization").
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from binseg._checks import InputError
from binseg.network.torchfile import load_plain_torch_file

#: VGG16 configuration "D": output channels of each 3x3 conv, "M" for a 2x2 max pooling.
VGG16_LAYERS = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")
#: Index in ``features`` of the pooling layers whose outputs the FCN-8s decoder fuses (pool3, pool4, pool5).
_POOL3, _POOL4, _POOL5 = 16, 23, 30
#: Standard deviation of the decoder's initial weights (the paper: N(0, 0.02)).
DECODER_INIT_STD = 0.02


def _vgg16_features(in_channels: int, base_channels: int = 64) -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = in_channels
    for item in VGG16_LAYERS:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            width = item * base_channels // 64
            layers += [nn.Conv2d(channels, width, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = width
    return nn.Sequential(*layers)


class FCN8s(nn.Module):
    """FCN-8s: VGG16 conv1_1 ... conv5_3, fc6/fc7 as convolutions, predictions of conv7, pool4 and pool3
    fused with 2x, 2x and 8x learned (transposed-convolution) upsampling.

    Padding 1 on every 3x3 conv (instead of the original's 100 + crop) keeps each stage exactly 1/2 of the
    previous one, so a frame that is a multiple of 32 comes back at its own size with no cropping.

    Parameters
    ----------
    in_channels : input channels (1: the standardized height map).
    num_classes : output channels (2: background, workpiece).
    fc_channels : width of fc6/fc7 (4096 in VGG16; smaller only for tests).
    dropout : drop probability after fc6 and fc7 (0.5 in FCN).
    base_channels : width of conv1 (64 in VGG16, whose ImageNet weights need it); every stage keeps VGG16's
        ratios (x1, x2, x4, x8, x8). Smaller only for tests and quick CPU runs.
    """

    def __init__(self, in_channels: int = 1, num_classes: int = 2, fc_channels: int = 4096, dropout: float = 0.5,
                 base_channels: int = 64):
        super().__init__()
        self.features = _vgg16_features(in_channels, base_channels)
        pool3_channels, pool5_channels = 4 * base_channels, 8 * base_channels
        self.fc6 = nn.Conv2d(pool5_channels, fc_channels, kernel_size=7, padding=3)
        self.fc7 = nn.Conv2d(fc_channels, fc_channels, kernel_size=1)
        self.drop = nn.Dropout2d(dropout)
        self.score_fr = nn.Conv2d(fc_channels, num_classes, kernel_size=1)
        self.score_pool4 = nn.Conv2d(pool5_channels, num_classes, kernel_size=1)
        self.score_pool3 = nn.Conv2d(pool3_channels, num_classes, kernel_size=1)
        # kernel 2f, stride f, padding f/2: exactly f-times larger output, as in FCN's bilinear-shaped kernels.
        self.upscore2 = nn.ConvTranspose2d(num_classes, num_classes, kernel_size=4, stride=2, padding=1, bias=False)
        self.upscore_pool4 = nn.ConvTranspose2d(num_classes, num_classes, kernel_size=4, stride=2, padding=1,
                                                bias=False)
        self.upscore8 = nn.ConvTranspose2d(num_classes, num_classes, kernel_size=16, stride=8, padding=4, bias=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.features:
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                nn.init.zeros_(module.bias)
        for module in (self.fc6, self.fc7):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            nn.init.zeros_(module.bias)
        for module in self.decoder_modules():
            nn.init.normal_(module.weight, mean=0.0, std=DECODER_INIT_STD)
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def decoder_modules(self) -> list[nn.Module]:
        return [self.score_fr, self.score_pool4, self.score_pool3, self.upscore2, self.upscore_pool4, self.upscore8]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pool3 = self.features[: _POOL3 + 1](x)
        pool4 = self.features[_POOL3 + 1: _POOL4 + 1](pool3)
        pool5 = self.features[_POOL4 + 1: _POOL5 + 1](pool4)
        conv7 = self.drop(torch.relu(self.fc7(self.drop(torch.relu(self.fc6(pool5))))))
        fused4 = self.upscore2(self.score_fr(conv7)) + self.score_pool4(pool4)
        fused3 = self.upscore_pool4(fused4) + self.score_pool3(pool3)
        return self.upscore8(fused3)


def build_fcn8s(*, fc_channels: int = 4096, dropout: float = 0.5, base_channels: int = 64,
                in_channels: int = 1) -> FCN8s:
    """The registry's builder: in_channels input channels (PreprocessConfig.input_channels), two classes."""
    return FCN8s(in_channels=in_channels, num_classes=2, fc_channels=fc_channels, dropout=dropout,
                 base_channels=base_channels)


def load_vgg16_backbone(model: FCN8s, path: Path) -> list[str]:
    """Copy torchvision ``vgg16`` ImageNet weights from a local ``.pth`` file into the encoder.

    The three RGB filters of conv1_1 are summed into one (a grey image through the RGB filters gives the
    same response as the summed filter on that grey image), the height channel's; a slope channel's filters
    start at zero (as build.widen_input). classifier.0 / classifier.3 become fc6 / fc7
    when fc_channels is 4096. Nothing is downloaded. Returns the names of the parameters that were set.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained backbone not found: {path}")
    state = load_plain_torch_file(path, what="pretrained backbone", kind="torch state dict",
                                  hint="pass torchvision's vgg16 ImageNet weights (.pth)")
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not any(str(k).startswith("features.") for k in state):
        raise InputError(f"pretrained backbone {path} must be a torchvision vgg16 state dict "
                         "(keys features.0.weight ...), got other keys")
    own = model.state_dict()
    updates = {}
    for name, value in state.items():
        if name.startswith("features.") and name in own:
            if name == "features.0.weight" and value.shape[1] != own[name].shape[1]:
                value = value.sum(dim=1, keepdim=True)
                extra = own[name].shape[1] - 1
                value = torch.cat([value, value.new_zeros((value.shape[0], extra, *value.shape[2:]))], dim=1)
            updates[name] = value
    for source, target in (("classifier.0", "fc6"), ("classifier.3", "fc7")):
        weight = state.get(f"{source}.weight")
        if weight is not None and weight.numel() == own[f"{target}.weight"].numel():
            updates[f"{target}.weight"] = weight.reshape(own[f"{target}.weight"].shape)
            updates[f"{target}.bias"] = state[f"{source}.bias"]
    for name, value in updates.items():
        if value.shape != own[name].shape:
            if own["features.0.weight"].shape[0] != 64:
                raise InputError(f"pretrained backbone {path} is a full-width VGG16, but this FCN-8s has "
                                 f"base_channels={own['features.0.weight'].shape[0]}; drop --hyper base_channels")
            raise InputError(f"pretrained backbone {path}: {name} must have shape {tuple(own[name].shape)}, "
                             f"got {tuple(value.shape)}; is it a vgg16 (not vgg16_bn or vgg19) state dict?")
    missing = [name for name in own if name.startswith("features.") and name not in updates]
    if missing:
        raise InputError(f"pretrained backbone {path} lacks {len(missing)} encoder tensors (e.g. {missing[0]}); "
                         "it must be a torchvision vgg16 state dict")
    model.load_state_dict(updates, strict=False)
    return sorted(updates)
